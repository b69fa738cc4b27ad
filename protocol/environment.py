"""The run's environment as data: obstacles and the navigation reference x_r(t), v_r(t).

Pure (numpy only), shared by the world (which senses obstacles and tells agents the reference,
``world.physics``), the batch engine, metrics and the recorder.  A scenario's ``[[obstacles]]``
and ``[target]`` tables (``runconfig.scenario``) become an :class:`Environment`, stored in the
run's configuration (``RunConfig.environment``).  See docs/model.md, "Obstacles and targets".

Obstacles (any dim, 2 or 3):

- ``sphere``: centre y_k, radius R_k (a disc in 2D);
- ``wall``: the hyperplane through y_k with unit normal a_k; the free side is the one a_k
  points to, the half-space behind it is the obstacle;
- ``segment``: a capsule, every point within w of the segment [A, B] (a straight wall of
  thickness 2 w with rounded ends).

Each obstacle k seen by agent i at (q_i, p_i) is a virtual *beta-agent* (qhat_ik, phat_ik) on
its boundary (Olfati-Saber, "Flocking for multi-agent dynamic systems", IEEE TAC 51(3), 2006,
section VII, Lemma 4 and Algorithm 3): :func:`beta_agents`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.config import ConfigError
from protocol.geometry import norm

# -- obstacles ----------------------------------------------------------------------------


def _vec(d: dict[str, Any], name: str, dim: int, who: str) -> tuple[float, ...]:
    val = d.get(name)
    if not isinstance(val, list | tuple) or len(val) != dim:
        got = (
            f" (it has {len(val)}: a scenario written for dim {len(val)}?)"
            if isinstance(val, list | tuple)
            else ""
        )
        raise ConfigError(f"{who}: {name} must be a list of {dim} numbers, one per dim{got}")
    out = []
    for c in val:
        if isinstance(c, bool) or not isinstance(c, int | float) or not math.isfinite(c):
            raise ConfigError(f"{who}: {name} must contain finite numbers, got {c!r}")
        out.append(float(c))
    return tuple(out)


def _pos(d: dict[str, Any], name: str, who: str) -> float:
    val = d.get(name)
    if (
        isinstance(val, bool)
        or not isinstance(val, int | float)
        or not (math.isfinite(val) and val > 0)
    ):
        raise ConfigError(f"{who}: {name} must be a finite number > 0, got {val!r}")
    return float(val)


def _num(d: dict[str, Any], name: str, who: str, default: float | None = None) -> float:
    val = d.get(name, default)
    if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
        raise ConfigError(f"{who}: {name} must be a finite number, got {val!r}")
    return float(val)


def _known(d: dict[str, Any], allowed: set[str], who: str) -> None:
    bad = set(d) - allowed
    if bad:
        raise ConfigError(f"{who}: unknown key(s) {sorted(bad)}")


@dataclass(frozen=True)
class Sphere:
    """A disc (2D) or ball (3D): centre y_k (m), radius R_k (m)."""

    centre: tuple[float, ...]
    radius: float
    kind: str = "sphere"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "centre": list(self.centre), "radius": self.radius}


@dataclass(frozen=True)
class Wall:
    """The hyperplane through ``point`` y_k with unit ``normal`` a_k (normalised when read);
    the obstacle is the half-space (q - y_k) . a_k < 0."""

    point: tuple[float, ...]
    normal: tuple[float, ...]
    kind: str = "wall"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "point": list(self.point), "normal": list(self.normal)}


@dataclass(frozen=True)
class Segment:
    """A capsule: every point within ``radius`` w (m) of the segment [``a``, ``b``] (m)."""

    a: tuple[float, ...]
    b: tuple[float, ...]
    radius: float
    kind: str = "segment"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "a": list(self.a), "b": list(self.b), "radius": self.radius}


Obstacle = Sphere | Wall | Segment


def obstacle_from_dict(d: dict[str, Any], dim: int, who: str = "obstacle") -> Obstacle:
    """One obstacle from a scenario's ``[[obstacles]]`` table, checked; ConfigError if bad."""
    if not isinstance(d, dict):
        raise ConfigError(f"{who}: expected a table")
    kind = d.get("kind")
    if kind == "sphere":
        _known(d, {"kind", "centre", "radius"}, who)
        return Sphere(_vec(d, "centre", dim, who), _pos(d, "radius", who))
    if kind == "wall":
        _known(d, {"kind", "point", "normal"}, who)
        nrm = np.array(_vec(d, "normal", dim, who))
        length = float(norm(nrm))
        if length == 0.0:
            raise ConfigError(f"{who}: normal must not be zero")
        return Wall(_vec(d, "point", dim, who), tuple((nrm / length).tolist()))
    if kind == "segment":
        _known(d, {"kind", "a", "b", "radius"}, who)
        a, b = _vec(d, "a", dim, who), _vec(d, "b", dim, who)
        ab = np.subtract(b, a)
        if float(ab @ ab) == 0.0:  # equal, or so close that |b - a|^2 underflows (NaN metrics)
            raise ConfigError(f"{who}: a and b must differ (a point is a sphere)")
        return Segment(a, b, _pos(d, "radius", who))
    raise ConfigError(f"{who}: kind must be sphere, wall or segment, got {kind!r}")


def signed_distance(ob: Obstacle, q: np.ndarray) -> np.ndarray:
    """(N,) distance of each row of ``q`` to the obstacle's boundary: > 0 outside, < 0 inside."""
    q = np.asarray(q, dtype=float)
    if isinstance(ob, Sphere):
        return norm(q - np.asarray(ob.centre)) - ob.radius
    if isinstance(ob, Wall):
        return _dot(q - np.asarray(ob.point), np.asarray(ob.normal))
    c, _, _ = _closest_on_segment(ob, q)
    return norm(q - c) - ob.radius


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product, summed in component order (as :func:`protocol.geometry.norm`)."""
    s = a[..., 0] * b[..., 0]
    for c in range(1, a.shape[-1]):
        s = s + a[..., c] * b[..., c]
    return s


def _closest_on_segment(ob: Segment, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(closest point c, unit axis e, interior mask) of each row of q on the segment [a, b]."""
    a, b = np.asarray(ob.a), np.asarray(ob.b)
    ab = b - a
    length = float(norm(ab))
    e = ab / length
    s = _dot(q - a, e)
    inner = (s > 0.0) & (s < length)
    s = np.clip(s, 0.0, length)
    return a + s[:, None] * e, e, inner


def beta_agents(
    ob: Obstacle, q: np.ndarray, p: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(qhat, phat, valid) of the beta-agent of obstacle ``ob`` for every row (q_i, p_i).

    Olfati-Saber 2006, section VII (Lemma 4), with P = I - a_k a_k^T:

    - sphere (y_k, R_k): mu = R_k / ||q_i - y_k||, a_k = (q_i - y_k) / ||q_i - y_k||,
      qhat = mu q_i + (1 - mu) y_k, phat = mu P p_i;
    - wall (y_k, a_k): qhat = P q_i + (I - P) y_k, phat = P p_i;
    - segment (capsule of radius w about [A, B], closest point c_i, unit axis e): outside the
      ends, the sphere of centre c_i and radius w; beside the segment, qhat = c_i + w a_k with
      a_k = (q_i - c_i) / ||q_i - c_i|| and phat = e e^T p_i + mu (I - e e^T - a_k a_k^T) p_i,
      mu = w / ||q_i - c_i|| (in 2D, the wall's P p_i: the boundary there is straight).

    ``valid`` is False where the direction a_k is undefined (q_i at a sphere's centre or on a
    segment's axis): no beta-agent there.  qhat lies on the boundary (inside agents too).
    """
    q = np.asarray(q, dtype=float)
    p = np.asarray(p, dtype=float)
    if isinstance(ob, Wall):
        a = np.asarray(ob.normal)
        qhat = q - _dot(q - np.asarray(ob.point), a)[:, None] * a
        phat = p - _dot(p, a)[:, None] * a
        return qhat, phat, np.ones(q.shape[0], dtype=bool)
    if isinstance(ob, Sphere):
        y = np.broadcast_to(np.asarray(ob.centre), q.shape)
        inner = None
    else:
        y, e, inner = _closest_on_segment(ob, q)
    rel = q - y
    dist = norm(rel)
    valid = dist > 0.0
    safe = np.where(valid, dist, 1.0)
    mu = ob.radius / safe
    a = rel / safe[:, None]
    pa = _dot(p, a)[:, None] * a
    if inner is None:
        qhat = mu[:, None] * q + (1.0 - mu)[:, None] * y
        phat = mu[:, None] * (p - pa)
    else:
        qhat = y + ob.radius * a
        pe = _dot(p, e)[:, None] * e
        cap = mu[:, None] * (p - pa)
        side = pe + mu[:, None] * (p - pe - pa)
        phat = np.where(inner[:, None], side, cap)
    return qhat, phat, valid


# -- the navigation reference x_r(t), v_r(t) ----------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """x_r(t) and v_r(t) = dx_r/dt (exact), one of:

    - ``fixed``: x_r = ``point``, v_r = 0;
    - ``line``: x_r = ``start`` + t ``velocity``;
    - ``circle``: x_r = ``centre`` + R (cos(w t + phi), sin(w t + phi)) in the first two axes
      (``radius`` R, ``omega`` w rad/s, ``phase`` phi rad);
    - ``lemniscate`` (Gerono's figure eight): x_r = ``centre`` + (A sin(w t),
      (A / 2) sin(2 w t)) in the first two axes (``size`` A, ``omega`` w);
    - ``waypoints``: piecewise linear through ``points`` at ``times`` (ascending), held at
      the first point before times[0] and at the last after times[-1]; v_r is the slope of
      the segment t lies in (the right derivative at a waypoint).
    """

    kind: str
    data: dict[str, Any] = field(default_factory=dict)

    def at(self, t: float, dim: int) -> tuple[list[float], list[float]]:
        """(x_r(t), v_r(t)) as lists of ``dim`` Python floats."""
        d = self.data
        if self.kind == "fixed":
            return list(d["point"]), [0.0] * dim
        if self.kind == "line":
            v = list(d["velocity"])
            return [s + t * c for s, c in zip(d["start"], v, strict=True)], v
        x = list(d.get("centre", d.get("points", [[0.0] * dim])[0]))
        v = [0.0] * dim
        if self.kind == "circle":
            rad, w, ph = d["radius"], d["omega"], d["phase"]
            ang = w * t + ph
            x[0] += rad * math.cos(ang)
            x[1] += rad * math.sin(ang)
            v[0] = -rad * w * math.sin(ang)
            v[1] = rad * w * math.cos(ang)
            return x, v
        if self.kind == "lemniscate":
            size, w = d["size"], d["omega"]
            x[0] += size * math.sin(w * t)
            x[1] += 0.5 * size * math.sin(2.0 * w * t)
            v[0] = size * w * math.cos(w * t)
            v[1] = size * w * math.cos(2.0 * w * t)
            return x, v
        # waypoints
        pts, times = d["points"], d["times"]
        if t < times[0]:
            return list(pts[0]), v
        for m in range(len(times) - 1):
            t0, t1 = times[m], times[m + 1]
            if t < t1:
                a, b = pts[m], pts[m + 1]
                rate = [(bc - ac) / (t1 - t0) for ac, bc in zip(a, b, strict=True)]
                return [ac + (t - t0) * rc for ac, rc in zip(a, rate, strict=True)], rate
        return list(pts[-1]), v

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **self.data}


TRAJECTORY_KEYS = {
    "fixed": {"point"},
    "line": {"start", "velocity"},
    "circle": {"centre", "radius", "omega", "phase"},
    "lemniscate": {"centre", "size", "omega"},
    "waypoints": {"points", "times"},
}


def trajectory_from_dict(d: dict[str, Any], dim: int, who: str = "target") -> Trajectory:
    """A scenario's ``[target]`` table, checked; ConfigError if bad."""
    if not isinstance(d, dict):
        raise ConfigError(f"{who}: expected a table")
    kind = d.get("kind")
    if kind not in TRAJECTORY_KEYS:
        raise ConfigError(f"{who}: kind must be one of {sorted(TRAJECTORY_KEYS)}, got {kind!r}")
    _known(d, TRAJECTORY_KEYS[kind] | {"kind"}, who)
    data: dict[str, Any] = {}
    if kind == "fixed":
        data["point"] = list(_vec(d, "point", dim, who))
    elif kind == "line":
        data["start"] = list(_vec(d, "start", dim, who))
        data["velocity"] = list(_vec(d, "velocity", dim, who))
    elif kind == "circle":
        data["centre"] = list(_vec(d, "centre", dim, who))
        data["radius"] = _pos(d, "radius", who)
        data["omega"] = _num(d, "omega", who)
        data["phase"] = _num(d, "phase", who, 0.0)
    elif kind == "lemniscate":
        data["centre"] = list(_vec(d, "centre", dim, who))
        data["size"] = _pos(d, "size", who)
        data["omega"] = _num(d, "omega", who)
    else:
        pts, times = d.get("points"), d.get("times")
        if not isinstance(pts, list) or len(pts) < 1:
            raise ConfigError(f"{who}: points must be a list of at least one point")
        data["points"] = [list(_vec({"p": p}, "p", dim, f"{who} points")) for p in pts]
        if not isinstance(times, list) or len(times) != len(pts):
            raise ConfigError(f"{who}: times must have one time per point")
        data["times"] = [_num({"t": t}, "t", f"{who} times") for t in times]
        if any(b <= a for a, b in zip(data["times"], data["times"][1:], strict=False)):
            raise ConfigError(f"{who}: times must be strictly ascending")
    return Trajectory(kind, data)


@dataclass(frozen=True)
class Environment:
    """Obstacles and the navigation reference of a run; empty: open space, each agent's own
    fixed x_r, v_r (the law of the paper, bit for bit)."""

    obstacles: tuple[Obstacle, ...] = ()
    target: Trajectory | None = None

    def __bool__(self) -> bool:
        return bool(self.obstacles) or self.target is not None

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.obstacles:
            out["obstacles"] = [o.to_dict() for o in self.obstacles]
        if self.target is not None:
            out["target"] = self.target.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, dim: int) -> Environment:
        d = d or {}
        _known(d, {"obstacles", "target"}, "environment")
        obs = d.get("obstacles", [])
        if not isinstance(obs, list):
            raise ConfigError("obstacles must be a list of tables ([[obstacles]])")
        return cls(
            tuple(obstacle_from_dict(o, dim, f"obstacle {k}") for k, o in enumerate(obs)),
            trajectory_from_dict(d["target"], dim) if "target" in d else None,
        )

    def reference(self, t: float, dim: int) -> tuple[list[float], list[float]] | None:
        """(x_r(t), v_r(t)), or None without a target (each agent keeps its own x_r, v_r)."""
        return None if self.target is None else self.target.at(t, dim)

    def sense(
        self, x: np.ndarray, v: np.ndarray, r: np.ndarray
    ) -> tuple[list[list[list[float]]], list[list[list[float]]]]:
        """Every agent's beta-agents: (bx, bv), bx[a] the positions qhat_ik (lists of floats)
        of the obstacles k (in the environment's order) with ||qhat_ik - q_a|| < r_a (the
        agent's own sensing range), bv[a] their velocities phat_ik."""
        n = x.shape[0]
        bx: list[list[list[float]]] = [[] for _ in range(n)]
        bv: list[list[list[float]]] = [[] for _ in range(n)]
        for ob in self.obstacles:
            qh, ph, ok = beta_agents(ob, x, v)
            seen = ok & (norm(qh - x) < r)
            rows = np.flatnonzero(seen).tolist()
            if rows:
                qs, ps = qh[rows].tolist(), ph[rows].tolist()
                for a, qa, pa in zip(rows, qs, ps, strict=True):
                    bx[a].append(qa)
                    bv[a].append(pa)
        return bx, bv

    def clearance(self, x: np.ndarray) -> np.ndarray:
        """(n,) each agent's signed distance to the nearest obstacle (inf without any)."""
        out = np.full(x.shape[0], math.inf)
        for ob in self.obstacles:
            out = np.minimum(out, signed_distance(ob, x))
        return out
