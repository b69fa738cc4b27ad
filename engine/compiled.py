"""The batch engine's step compiled with numba: model steps 1-8 and the per-step metrics of
``engine.batch.Batch``, flock by flock, many steps per call.

Numpy's per-call overhead makes a step of one flock of 30 about 150 calls of 1-3 us each; a
compiled loop over the pairs does the same work in a few microseconds.  The law is not
rewritten here: the kernel calls the scalar law functions themselves (``agent.law.cohesion1``,
``bump1``, ``agent.norms.sigma1``, ``rho1``, compiled with ``numba.njit``), in the order of
``agent.law.Agent``.  What the kernel re-expresses is orchestration only, each function named
after the one it mirrors: sensing (``Batch.sense``), components and pins
(``world.physics.pair_components``, ``select_pins_rows``), memory, command and negotiation
(``Batch.advance``, ``command``, ``negotiate``), integration (``physics.integrate_rows``) and
the metrics (``Batch.metrics``).

It covers the dense index (n <= ``physics.DENSE_MAX_N``) with the flat pair memory, any
per-agent parameters, roles (adversaries' s(t) from their kind, computed in Python per step
and passed in), the negotiate and bump switches, per-agent u_max,i and v_max,i, dim 2 and 3.
Everything else falls back to the numpy step (:func:`ineligible` says why): the trust
extension, obstacles and moving targets, the k-d tree index, the sparse memory.

The memory (``PairMemory``: seen, d, dhat), x, v, pins, labels and degrees are the
``Batch``'s own arrays, changed in place, so ``Batch.flock_state`` and the recording read them
as after a numpy step.  Whole steps of many flocks are split over threads (the kernels hold
no GIL; flocks never meet, so each thread writes its own rows, pairs and memory).

Numba's ``x ** 6`` may multiply where Python calls ``pow``, so the numbers are the
reference's to ~1e-15 a step, not in every bit (``tests/test_batch.py`` checks both kernels
against the reference runner).
"""

from __future__ import annotations

import hashlib
import inspect
import logging
import marshal
import math
import os
import threading

import numpy as np

from agent import law, norms
from protocol.config import ConfigError
from world.metrics import METRIC_NAMES

KERNELS = ("auto", "numpy", "compiled")  # run_batch(kernel=...), spawn.py --kernel
THREAD_MIN_FLOCKS = 64  # from this many flocks, whole steps split the flocks over threads

# columns of the per-agent parameter table (CompiledStep.par)
R, D0, DMIN, DMAX, KC, KA, EPS, H, SIGR, KNX, KNV, A, G, P, UB, VB, NEG, BUMP, HON, ADV = range(20)
NPAR = 20
M = len(METRIC_NAMES)
(EDGES, COMPS, PINS, EMEAN, EMIN, EMAX, PMEAN, VIOL, SERR, VMAX, CDIST) = (
    METRIC_NAMES.index(name)
    for name in (
        "edges", "components", "pins", "edge_mean", "edge_min", "edge_max", "pair_mean",
        "violations", "sep_error", "max_speed", "centroid_dist",
    )
)  # fmt: skip


def ineligible(batch: object) -> str | None:
    """Why the compiled step does not cover ``batch`` (an ``engine.batch.Batch``), or None
    when it does: the one place that decides."""
    if batch.trust is not None:
        return "the trust extension"
    if batch.env.env:
        return "obstacles or a moving target"
    if batch.index != "dense":
        return "the k-d tree index (n > 40)"
    if not batch.memory.dense:
        return "a sparse pair memory (B n^2 above DENSE_MEMORY_MAX)"
    return None


def choose(
    batch: object, kernel: str, pairs: type, threads: int | None = None
) -> CompiledStep | None:
    """The compiled step for ``batch`` when ``kernel`` is "compiled", or "auto" and the batch
    is covered; None for the numpy step.  ``pairs``: ``engine.batch.Pairs``, what
    :meth:`CompiledStep.sense` returns (passed in: engine.batch imports this module);
    ``threads``: see :func:`threads_for`."""
    if kernel not in KERNELS:
        raise ConfigError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    if kernel == "numpy":
        return None
    why = ineligible(batch)
    if why is None:
        try:
            return CompiledStep(batch, pairs, threads_for(batch.B, threads))
        except (ImportError, OSError, MemoryError) as e:  # numba or LLVM: a ulimit -v
            # (numba compiles at the first call, outside this: a MemoryError there ends the
            # run, which spawn says in one line)
            why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            if kernel == "compiled":
                if isinstance(e, MemoryError):  # out of memory: a failure, not bad input
                    raise
                raise ConfigError(
                    f"the compiled kernel's numba failed to load or compile ({why})"
                ) from None
            logging.getLogger(__name__).warning(
                "numba failed to load or compile (%s): the numpy kernel instead (the same "
                "numbers to ~1e-15 a step, slower)",
                why,
            )
            return None
    if kernel == "compiled":
        raise ConfigError(f"the compiled kernel does not cover {why}: use kernel auto or numpy")
    return None


def threads_for(flocks: int, threads: int | None) -> int:
    """Threads for whole steps: ``threads`` if given, else every CPU this process may use
    once the batch has THREAD_MIN_FLOCKS flocks (one thread below).  Flocks never meet, so
    the numbers are the same bits with any number of threads."""
    if threads is not None:
        return max(1, int(threads))
    if flocks < THREAD_MIN_FLOCKS:
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _law_stamp() -> str:
    """A hash of the law functions' source: numba's cache does not see a change in a called
    function, so the kernels close over this and their cache key changes with the law."""
    h = hashlib.sha256()
    for f in (law.cohesion1, law.bump1, norms.sigma1, norms.rho1):
        try:
            h.update(inspect.getsource(f).encode())
        except (OSError, TypeError):  # no source (bytecode only): the code object itself
            h.update(marshal.dumps(f.__code__))
    return h.hexdigest()


def _kernels(stamp: str) -> tuple:
    """The kernels, closed over the law's ``stamp`` (their cache key); the scalar law and
    the per-flock kernels are module globals, so that a caller's closure holds the stamp
    alone.  numba is imported here: a batch the kernels do not cover never loads it."""
    global cohesion1, bump1, sigma1, rho1, row_norm, limit_row
    global sense_flock, metrics_flock, advance_flock
    import numba

    def jit(fn):  # numba.njit(cache=True, nogil=True), uncached where it cannot be written
        try:
            return numba.njit(cache=True, nogil=True)(fn)
        except RuntimeError:  # nowhere to write numba's cache: compiled in every process
            return numba.njit(nogil=True)(fn)

    # the scalar law, compiled: the very functions the agent runs
    cohesion1 = jit(law.cohesion1)
    bump1 = jit(law.bump1)
    sigma1 = jit(norms.sigma1)
    rho1 = jit(norms.rho1)

    @jit
    def row_norm(a, i):
        """||a_i|| as protocol.geometry.norm: sqrt of the squares summed in component order."""
        s = a[i, 0] * a[i, 0]
        for c in range(1, a.shape[1]):
            s = s + a[i, c] * a[i, c]
        return math.sqrt(s)

    @jit
    def limit_row(a, i, bound):
        """physics.limit on row i of ``a`` in place: a_i (bound / ||a_i||) where ||a_i|| >
        bound (model step 8, as physics.integrate_rows' _limit_rows)."""
        nrm = row_norm(a, i)
        if nrm > bound:
            for c in range(a.shape[1]):
                a[i, c] = a[i, c] * (bound / nrm)

    @jit
    def sense_flock(f, k, n, pin_period, x, par, pi, pj, pdist, prel, pedge, pfound, pcount,
                    dall, deg, labels, best, pins, seen):  # fmt: skip
        """Batch.sense for flock f: the pairs with D_ij < r_i sorted by (i, j)
        (physics.block_geometry, the one norm), mutual edges (physics.mutual), components
        (physics.pair_components), pins when k % pin_period == 0 (physics.select_pins_rows),
        whether each pair is remembered (PairMemory.find)."""
        dim = x.shape[1]
        lo = f * n
        for a in range(n):  # D of every pair once: D_ji is D_ij in every bit
            i = lo + a
            labels[i] = i
            deg[i] = 0
            dall[i, a] = 0.0
            for b in range(a + 1, n):
                j = lo + b
                r0 = x[i, 0] - x[j, 0]
                s = r0 * r0
                for c in range(1, dim):
                    rc = x[i, c] - x[j, c]
                    s = s + rc * rc
                dall[i, b] = dall[j, a] = math.sqrt(s)
        q = base = f * n * (n - 1)
        for a in range(n):  # the sensed pairs in (i, j) order, written without a branch
            i = lo + a
            for b in range(n):
                if b == a:
                    continue
                pi[q] = i
                pj[q] = lo + b
                q += dall[i, b] < par[i, R]
        pcount[f] = q - base
        for e in range(base, q):  # then the rest of each sensed pair
            i, j = pi[e], pj[e]
            dist = pdist[e] = dall[i, j - lo]
            for c in range(dim):
                prel[e, c] = x[i, c] - x[j, c]
            pedge[e] = dist < par[j, R]
            pfound[e] = seen[i * n + j - lo]
        for e in range(base, q):  # union-find, the smaller root the parent: labels = min row
            if pedge[e]:
                deg[pi[e]] += 1
                if pi[e] < pj[e]:
                    ra, rb = pi[e], pj[e]
                    while labels[ra] != ra:
                        ra = labels[ra]
                    while labels[rb] != rb:
                        rb = labels[rb]
                    if ra < rb:
                        labels[rb] = ra
                    elif rb < ra:
                        labels[ra] = rb
        for i in range(lo, lo + n):
            r = i
            while labels[r] != r:
                r = labels[r]
            labels[i] = r
        if k % pin_period == 0:  # largest degree per component, smallest row on ties; leaves
            for i in range(lo, lo + n):
                best[i] = -1
            for i in range(lo, lo + n):
                b = best[labels[i]]
                if b < 0 or deg[i] > deg[b]:
                    best[labels[i]] = i
            for i in range(lo, lo + n):
                pins[i] = deg[i] == 1
            for i in range(lo, lo + n):
                if best[i] >= 0:
                    pins[best[i]] = True

    @jit
    def metrics_flock(f, n, x, v, par, x_r0, pi, pj, pdist, pedge, pfound, pcount, dall,
                      labels, pins, seen, dmem, dhmem, out):  # fmt: skip
        """Batch.metrics for flock f (world.metrics.step_metrics) into ``out`` (M,), on the
        state at the start of the step with the memory before its first sightings."""
        dim = x.shape[1]
        lo = f * n
        base = f * n * (n - 1)
        ne, esum, emin, emax = 0, 0.0, math.inf, -math.inf
        nerr, serr, viol = 0, 0.0, 0
        for q in range(base, base + pcount[f]):
            i, j = pi[q], pj[q]
            if pedge[q] and i < j:
                ne += 1
                esum += pdist[q]
                emin = min(emin, pdist[q])
                emax = max(emax, pdist[q])
            if pfound[q]:
                key = i * n + (j - lo)
                nerr += 1
                serr += abs(dhmem[key] - dmem[key])
            rkey = j * n + (i - lo)
            if seen[rkey]:
                dji = dmem[rkey]
                if dji < par[i, DMIN] or dji > par[i, DMAX]:
                    viol += 1
        comps, npins, vmax = 0, 0, 0.0
        for i in range(lo, lo + n):
            comps += labels[i] == i
            npins += pins[i]
            vmax = max(vmax, row_norm(v, i))
        psum = 0.0
        for a in range(n):
            for b in range(a + 1, n):
                psum += dall[lo + a, b]
        cd = 0.0
        for c in range(dim):
            xs = 0.0
            for i in range(lo, lo + n):
                xs += x[i, c]
            e = xs / n - x_r0[f, c]
            cd = cd + e * e
        out[EDGES] = ne
        out[COMPS] = comps
        out[PINS] = npins
        out[EMEAN] = esum / ne if ne else math.nan
        out[EMIN] = emin if ne else math.nan
        out[EMAX] = emax if ne else math.nan
        out[PMEAN] = psum / (n * (n - 1) // 2) if n > 1 else math.nan
        out[VIOL] = viol
        out[SERR] = serr / nerr if nerr else math.nan
        out[VMAX] = vmax if n else 0.0
        out[CDIST] = math.sqrt(cd)

    @jit
    def advance_flock(f, n, ts, x, v, u, par, x_r, v_r, pi, pj, pdist, prel, pfound, pcount,
                      pins, seen, dmem, dhmem, sep):  # fmt: skip
        """Batch.advance for flock f: first sight (d0_i, or s(t) for an adversary, whose d_ij
        is s(t) for every neighbour), Batch.command (Agent.interaction: cohesion1 and
        alignment summed over the neighbours in id order, D = 0 left out; pinned agents
        subtract navigation), Batch.negotiate (Agent.negotiate, Adversary.update_memory),
        then physics.integrate_rows; ``sep`` (A,) the adversaries' s(k ts)."""
        stamp  # noqa: B018 (the law's hash: part of the cache key)
        dim = x.shape[1]
        lo = f * n
        base = f * n * (n - 1)
        top = base + pcount[f]
        for q in range(base, top):  # model step 5
            i = pi[q]
            key = i * n + (pj[q] - lo)
            adv = int(par[i, ADV])
            if not pfound[q]:
                seen[key] = True
                init = par[i, D0] if adv < 0 else sep[adv]
                dmem[key] = init
                dhmem[key] = init
            if adv >= 0:
                dmem[key] = sep[adv]
        for i in range(lo, lo + n):
            for c in range(dim):
                u[i, c] = 0.0
        for q in range(base, top):  # model step 6
            dist = pdist[q]
            if dist == 0.0:
                continue
            i, j = pi[q], pj[q]
            key = i * n + (j - lo)
            fc = cohesion1(dmem[key], dist, par[i, KC])
            w = par[i, KA] * rho1(sigma1(dist, par[i, EPS]) / par[i, SIGR], par[i, H])
            for c in range(dim):
                u[i, c] += fc * prel[q, c] + w * (v[j, c] - v[i, c])
        for i in range(lo, lo + n):
            if pins[i]:
                for c in range(dim):
                    nav = par[i, KNX] * (x[i, c] - x_r[i, c]) + par[i, KNV] * (v[i, c] - v_r[i, c])
                    u[i, c] = u[i, c] - nav
        for q in range(base, top):  # model step 7
            dist = pdist[q]
            i = pi[q]
            honest = par[i, HON] != 0.0
            moves = honest and par[i, NEG] != 0.0
            if dist == 0.0 or not (moves or not honest):
                continue
            key = i * n + (pj[q] - lo)
            dh = dhmem[key]
            dh = dh + par[i, A] * (dist - dh)
            if moves:
                vb = 1.0
                if par[i, BUMP] != 0.0:
                    vb = bump1(dh, par[i, DMIN], par[i, DMAX], par[i, P])
                d = dmem[key]
                dmem[key] = d - par[i, G] * vb * (d - dh)
            dhmem[key] = dh
        for i in range(lo, lo + n):  # model step 8
            limit_row(u, i, par[i, UB])
            for c in range(dim):
                x[i, c] = x[i, c] + ts * v[i, c]
                v[i, c] = v[i, c] + ts * u[i, c]
            limit_row(v, i, par[i, VB])

    @jit
    def run_steps(k0, k1, f0, f1, n, pin_period, ts, x, v, u, par, x_r, v_r, x_r0, pi, pj,
                  pdist, prel, pedge, pfound, pcount, dall, deg, labels, best, pins, seen,
                  dmem, dhmem, seps, mets):  # fmt: skip
        """Steps k0 .. k1 - 1 whole (sense, metrics into mets[:, k], advance) of flocks
        f0 .. f1 - 1, each through all of them in turn (flocks never meet: they touch
        disjoint rows, pairs and memory, so parts may run at once); ``seps`` (k1 - k0, A)."""
        stamp  # noqa: B018 (the law's hash: part of the cache key)
        for f in range(f0, f1):
            for k in range(k0, k1):
                sense_flock(f, k, n, pin_period, x, par, pi, pj, pdist, prel, pedge, pfound,
                            pcount, dall, deg, labels, best, pins, seen)  # fmt: skip
                metrics_flock(f, n, x, v, par, x_r0, pi, pj, pdist, pedge, pfound, pcount,
                              dall, labels, pins, seen, dmem, dhmem, mets[f, k])  # fmt: skip
                advance_flock(f, n, ts, x, v, u, par, x_r, v_r, pi, pj, pdist, prel, pfound,
                              pcount, pins, seen, dmem, dhmem, seps[k - k0])  # fmt: skip

    @jit
    def sense_all(k, n, pin_period, x, v, par, x_r0, pi, pj, pdist, prel, pedge, pfound,
                  pcount, dall, deg, labels, best, pins, seen, dmem, dhmem, out):  # fmt: skip
        """Sensing and metrics (``out`` (B, M)) of step k for every flock, no advance."""
        for f in range(x.shape[0] // n):
            sense_flock(f, k, n, pin_period, x, par, pi, pj, pdist, prel, pedge, pfound,
                        pcount, dall, deg, labels, best, pins, seen)  # fmt: skip
            metrics_flock(f, n, x, v, par, x_r0, pi, pj, pdist, pedge, pfound, pcount, dall,
                          labels, pins, seen, dmem, dhmem, out[f])  # fmt: skip

    @jit
    def advance_all(n, ts, x, v, u, par, x_r, v_r, pi, pj, pdist, prel, pfound, pcount, pins,
                    seen, dmem, dhmem, sep):  # fmt: skip
        """advance_flock for every flock, from the pairs of the last sense_all."""
        stamp  # noqa: B018 (the law's hash: part of the cache key)
        for f in range(x.shape[0] // n):
            advance_flock(f, n, ts, x, v, u, par, x_r, v_r, pi, pj, pdist, prel, pfound,
                          pcount, pins, seen, dmem, dhmem, sep)  # fmt: skip

    return run_steps, sense_all, advance_all


_KERNELS: tuple | None = None


def kernels() -> tuple:
    """(run_steps, sense_all, advance_all), built once a process (loaded from numba's cache
    when the law and this file are unchanged)."""
    global _KERNELS
    if _KERNELS is None:
        _KERNELS = _kernels(_law_stamp())
    return _KERNELS


class CompiledStep:
    """The compiled step of one ``engine.batch.Batch``: :meth:`run` whole steps, or
    :meth:`sense`, :meth:`metrics` and :meth:`advance` one step, as the Batch's own methods
    (the same arrays; ``Pairs`` of :meth:`sense` are copies)."""

    def __init__(self, batch: object, pairs: type, threads: int = 1) -> None:
        b, c = batch, batch.cols
        self.batch, self.pairs = b, pairs
        self.threads = max(1, min(int(threads), b.B))
        self.run_steps, self.sense_all, self.advance_all = kernels()
        w, N, n = b.world, b.N, b.n
        u_lim = b.env.u_lim if b.env.u_lim is not None else np.full(N, math.inf)
        v_lim = b.env.v_lim if b.env.v_lim is not None else np.full(N, math.inf)
        par = np.zeros((N, NPAR))
        for col, val in (
            (R, c.r), (D0, c.d0), (DMIN, c.d_min), (DMAX, c.d_max), (KC, c.k_c), (KA, c.k_a),
            (EPS, c.eps), (H, c.h), (SIGR, c.sigma_r), (KNX, c.k_nx[:, 0]),
            (KNV, c.k_nv[:, 0]), (A, c.a), (G, c.g), (P, c.p), (NEG, c.negotiate),
            (BUMP, c.bump), (HON, c.honest),
            (UB, np.minimum(w.u_max, u_lim)), (VB, np.minimum(w.v_max, v_lim)),
        ):  # fmt: skip
            par[:, col] = val
        par[:, ADV] = -1.0
        self.adversaries = b._adversaries
        for a, (row, *_) in enumerate(self.adversaries):
            par[row, ADV] = a
        self.par = par
        self.x_r = np.ascontiguousarray(c.x_r, dtype=float)
        self.v_r = np.ascontiguousarray(c.v_r, dtype=float)
        self.x_r0 = np.ascontiguousarray(b.x_r0, dtype=float)
        pmax = b.B * n * (n - 1)
        self.pi, self.pj = np.zeros(pmax, np.int64), np.zeros(pmax, np.int64)
        self.pdist, self.prel = np.zeros(pmax), np.zeros((pmax, b.dim))
        self.pedge, self.pfound = np.zeros(pmax, bool), np.zeros(pmax, bool)
        self.pcount = np.zeros(b.B, np.int64)
        self.dall, self.u = np.zeros((N, n)), np.zeros((N, b.dim))
        self.best = np.zeros(N, np.int64)
        b.deg = np.zeros(N, np.int64)
        b.labels = np.ascontiguousarray(b.labels, dtype=np.int64)
        b.x, b.v = np.ascontiguousarray(b.x), np.ascontiguousarray(b.v)

    def separations(self, k0: int, k1: int) -> np.ndarray:
        """(k1 - k0, A) every adversary's s(k ts), k = k0 .. k1 - 1 (their kind's ``at``)."""
        ts = self.batch.world.ts
        out = np.zeros((k1 - k0, len(self.adversaries)))
        for a, (_, kind, seed, i) in enumerate(self.adversaries):
            out[:, a] = [kind.at(k * ts, seed, i) for k in range(k0, k1)]
        return out

    def run(self, k0: int, k1: int, mets: np.ndarray) -> None:
        """Steps k0 .. k1 - 1 whole, their metrics into ``mets`` (B, steps + 1, M); the
        flocks split over ``threads`` threads (the kernel holds no GIL)."""
        b = self.batch
        seps = self.separations(k0, k1)
        cuts = np.linspace(0, b.B, self.threads + 1).astype(int).tolist()
        bounds = zip(cuts[:-1], cuts[1:], strict=True)
        parts = [(k0, k1, f0, f1, mets, seps) for f0, f1 in bounds if f1 > f0]
        errors: list[BaseException] = []

        def part(args: tuple) -> None:
            try:
                self._part(*args)
            except BaseException as e:  # re-raised in the caller's thread
                errors.append(e)

        others = [threading.Thread(target=part, args=(p,)) for p in parts[1:]]
        for t in others:
            t.start()
        part(parts[0])
        for t in others:
            t.join()
        if errors:
            raise errors[0]
        b.k = k1

    def _part(self, k0: int, k1: int, f0: int, f1: int, mets: np.ndarray, seps: np.ndarray) -> None:
        """run_steps for flocks f0 .. f1 - 1."""
        b = self.batch
        self.run_steps(
            k0, k1, f0, f1, b.n, b.world.pin_period, b.world.ts, b.x, b.v, self.u, self.par,
            self.x_r, self.v_r, self.x_r0, self.pi, self.pj, self.pdist, self.prel, self.pedge,
            self.pfound, self.pcount, self.dall, b.deg, b.labels, self.best, b.pins,
            b.memory.seen, b.memory.state["d"], b.memory.state["dhat"], seps, mets,
        )  # fmt: skip

    def sense(self) -> object:
        """Model steps 1-3 and the metrics at step k (kept for :meth:`metrics`); the sensed
        pairs as ``engine.batch.Pairs`` (copies, sorted by (i, j))."""
        b = self.batch
        self._mets = np.zeros((b.B, M))
        self.sense_all(
            b.k, b.n, b.world.pin_period, b.x, b.v, self.par, self.x_r0, self.pi, self.pj,
            self.pdist, self.prel, self.pedge, self.pfound, self.pcount, self.dall, b.deg,
            b.labels, self.best, b.pins, b.memory.seen, b.memory.state["d"],
            b.memory.state["dhat"], self._mets,
        )  # fmt: skip
        per, cnt = b.n * (b.n - 1), self.pcount  # flock f's pairs: f per .. f per + cnt[f]
        skip = np.arange(b.B) * per - (np.cumsum(cnt) - cnt)
        sel = np.arange(int(cnt.sum())) + np.repeat(skip, cnt)
        i, j = self.pi[sel], self.pj[sel]
        keys = i * b.n + (j - (i // b.n) * b.n)
        return self.pairs(
            i, j, keys, self.prel[sel], self.pdist[sel], self.pedge[sel], keys, self.pfound[sel]
        )

    def metrics(self, pr: object) -> np.ndarray:
        """(B, M): the metrics of the step :meth:`sense` sensed."""
        return self._mets

    def advance(self, pr: object) -> None:
        """Model steps 5-8 from the pairs of the last :meth:`sense`; then k += 1."""
        b = self.batch
        self.advance_all(
            b.n, b.world.ts, b.x, b.v, self.u, self.par, self.x_r, self.v_r, self.pi, self.pj,
            self.pdist, self.prel, self.pfound, self.pcount, b.pins, b.memory.seen,
            b.memory.state["d"], b.memory.state["dhat"], self.separations(b.k, b.k + 1)[0],
        )  # fmt: skip
        b.k += 1
