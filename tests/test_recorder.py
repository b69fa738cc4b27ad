"""The recorder: a recording read back through the Rerun SDK matches the run that made it."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("CI", "1")  # Rerun sends no analytics on CI

from procs import Procs, free_port, port_open, wait_for  # noqa: E402

from engine.runner import RunResult, run  # noqa: E402
from recorder.inprocess import record_run  # noqa: E402
from recorder.readback import RecordingError, _scan, load  # noqa: E402
from recorder.rrd import FLUSH_CELLS, FOOTER_MAX_STEPS, RunRecorder, default_path  # noqa: E402
from runconfig import scenario  # noqa: E402
from runconfig.run import RunConfig  # noqa: E402
from runconfig.stream import LiveStream  # noqa: E402
from world.metrics import METRIC_NAMES  # noqa: E402

STEPS = 200


def config(steps: int = STEPS, seed: int = 3, **over: object) -> RunConfig:
    sc = scenario.override(scenario.load("heterogeneous"), {"steps": steps, "seed": seed, **over})
    return scenario.resolve(sc)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunConfig, RunResult, Path]:
    cfg = config()
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    res, out = record_run(cfg, path, "test-run")
    assert out == path
    return cfg, res, path


def test_steps_positions_and_memory_are_exact(recorded: tuple) -> None:
    cfg, res, path = recorded
    rec = load(path)
    assert rec.steps == STEPS + 1
    assert rec.k.tolist() == list(range(STEPS + 1))
    assert not rec.truncated
    np.testing.assert_allclose(rec.t, res.t, rtol=0, atol=1e-9)
    for k in (0, 1, 57, STEPS):
        assert np.array_equal(rec.x[k], res.x[k]), k
        assert np.array_equal(rec.v[k], res.v[k]), k
        assert np.array_equal(rec.pins[k], res.pins[k]), k
    assert np.array_equal(rec.x, res.x)
    assert np.array_equal(rec.d, res.d, equal_nan=True)
    assert np.array_equal(rec.dhat, res.dhat, equal_nan=True)


def test_metrics_are_the_runners(recorded: tuple) -> None:
    _, res, path = recorded
    rec = load(path)
    assert np.array_equal(rec.metrics, res.metrics, equal_nan=True)
    assert rec.metrics.shape == (STEPS + 1, len(METRIC_NAMES))


def test_on_step_computes_the_same_metrics(tmp_path: Path) -> None:
    cfg = config(steps=100)
    recorder = RunRecorder(cfg, tmp_path / "a.rrd", run_id="a")
    res = run(cfg, on_step=recorder.on_step)  # metrics computed by the recorder itself
    recorder.close()
    assert np.array_equal(load(tmp_path / "a.rrd").metrics, res.metrics, equal_nan=True)


def test_parameters_come_from_properties(recorded: tuple) -> None:
    cfg, _, path = recorded
    rec = load(path)
    assert rec.run_id == "test-run"
    assert rec.config.to_dict() == cfg.to_dict()
    assert json.loads(rec.properties["config"]) == cfg.to_dict()
    assert rec.properties["scenario"] == "heterogeneous"
    assert rec.properties["seed"] == 3
    assert rec.properties["n"] == cfg.n
    assert rec.properties["rerun_version"].startswith("0.41")
    assert "disagree" in json.loads(rec.properties["versions"])
    for name in ("r", "d0", "d_min", "d_max", "k_d"):
        assert rec.agent_params[name] == [getattr(a, name) for a in cfg.agents], name
    assert rec.agent_params["role"] == ["honest"] * cfg.n


def test_recording_carries_blueprint_and_one_entity_per_quantity(recorded: tuple) -> None:
    from rerun.chunk import RrdReader

    _, _, path = recorded
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    assert len(reader.blueprints()) == 1
    entities = {ch.entity_path for ch in reader.stream()}
    expected = {
        "/state",
        "/world/agents",
        "/world/edges",
        "/world/pins",
        "/world/trails",
        "/world/target",
        "/agents/d",
        "/separation/error",
        *(f"/metrics/{name}" for name in METRIC_NAMES),
    }
    assert expected <= entities
    assert not any(re.search(r"/\d+$", e) for e in entities), "no per-agent entities"


def test_roles_and_changing_agents(tmp_path: Path) -> None:
    cfg = dataclasses.replace(config(steps=10), roles=("honest",) * 6 + ("close",))
    path = tmp_path / "roles.rrd"
    rng = np.random.default_rng(0)
    with RunRecorder(cfg, path, run_id="roles") as recorder:
        for k in range(6):
            ids = [0, 1, 2, 6] if k < 3 else [0, 2, 6]  # agent 1 leaves at k = 3
            m = len(ids)
            x = rng.uniform(-5, 5, (m, 2))
            d = np.where(np.eye(m, dtype=bool), np.nan, 10.0)
            recorder.log_step(k, k * 0.02, ids, x, np.zeros((m, 2)), np.ones(m, bool), d, d)
    rec = load(path)
    assert rec.steps == 6
    assert rec.roles[6] == "close"
    assert rec.agent_params["role"][6] == "close"
    assert np.isnan(rec.x[4, 1]).all() and not np.isnan(rec.x[1, 1]).any()
    assert np.isnan(rec.x[:, 3]).all()
    assert rec.d[0, 0, 6] == 10.0 and np.isnan(rec.d[0, 0, 3])


def test_dim_3(tmp_path: Path) -> None:
    cfg = config(steps=50, dim=3)
    res, path = record_run(cfg, tmp_path / "d3.rrd", "d3")
    rec = load(path)
    assert rec.x.shape == (51, cfg.n, 3)
    assert np.array_equal(rec.x, res.x)


def test_default_path() -> None:
    assert default_path("abc") == Path("runs/abc.rrd")
    assert default_path("abc", "elsewhere") == Path("elsewhere/abc.rrd")


def test_truncated_file_loads_up_to_last_flush(tmp_path: Path) -> None:
    cfg = config(steps=150)
    path = tmp_path / "t.rrd"
    recorder = RunRecorder(cfg, path, run_id="t", flush_steps=50, flush_seconds=1e9)
    sizes: dict[int, int] = {}

    def on_step(state: object) -> None:
        recorder.on_step(state)
        if recorder.steps_logged % 50 == 0:  # log_step has just flushed
            sizes[recorder.steps_logged] = path.stat().st_size

    res = run(cfg, on_step=on_step)
    recorder.close()
    data = path.read_bytes()
    assert sorted(sizes) == [50, 100, 150]
    for steps, size in sizes.items():
        for extra in (0, 7, 100, 2000):  # at the flush, inside the next header, mid-frame
            cut = tmp_path / f"cut-{steps}-{extra}.rrd"
            cut.write_bytes(data[: size + extra])
            rec = load(cut)
            assert rec.steps == steps, (steps, extra)
            assert np.array_equal(rec.x, res.x[:steps])
            assert np.array_equal(rec.metrics, res.metrics[:steps], equal_nan=True)
            assert rec.truncated  # no end-of-stream frame


def test_a_flush_holds_at_most_flush_cells_pair_cells(tmp_path: Path) -> None:
    # a recorder that fell behind logs many steps in one pass: its flushes stay as small as
    # FLUSH_CELLS says (the memory of the largest flush is kept), and every step is written
    n, steps = 30, 700
    batches: list[int] = []

    class Counting(RunRecorder):
        def _send(self, rows: list) -> None:
            batches.append(len(rows))
            super()._send(rows)

    cfg = config(steps=steps, n=n)
    path = tmp_path / "cells.rrd"
    recorder = Counting(cfg, path, run_id="cells", flush_steps=1000, flush_seconds=1e9)
    res = run(cfg, on_step=recorder.on_step)
    recorder.close()
    most = -(-FLUSH_CELLS // (n * n))  # the first step that reaches the bound flushes
    assert batches[:-1] == [most] * (len(batches) - 1) and 0 < batches[-1] <= most
    assert sum(batches) == steps + 1
    rec = load(path)
    assert rec.steps == steps + 1 and np.array_equal(rec.x, res.x)


def test_a_long_run_is_written_without_footer_and_still_reads_complete(tmp_path: Path) -> None:
    # Rerun builds its footer in memory for the whole run: a run of more than FOOTER_MAX_STEPS
    # steps leaves it out, and its clean close is told by the ``closed`` property instead
    with RunRecorder(config(steps=50), tmp_path / "short.rrd", run_id="s") as short_run:
        assert short_run.footer
    cfg = config(steps=FOOTER_MAX_STEPS + 1)
    path = tmp_path / "long.rrd"
    recorder = RunRecorder(cfg, path, run_id="long", flush_steps=40, flush_seconds=1e9)
    assert not recorder.footer
    short = config(steps=99)  # the first 100 steps of the long run are the short run's
    res = run(short, on_step=recorder.on_step)
    sizes = path.stat().st_size  # 80 steps flushed so far
    recorder.close()
    complete, ends = _scan(path)
    assert complete == path.stat().st_size and not ends  # every frame whole, no footer
    rec = load(path)
    assert not rec.truncated and rec.steps == 100
    assert np.array_equal(rec.x, res.x)
    assert np.array_equal(rec.metrics, res.metrics, equal_nan=True)
    # cut before the closed property: truncated, up to the last flush
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(path.read_bytes()[:sizes])
    rec = load(cut)
    assert rec.truncated and rec.steps == 80
    # footer= forces either way
    with RunRecorder(cfg, tmp_path / "on.rrd", run_id="on", footer=True) as forced:
        assert forced.footer
    with RunRecorder(config(steps=50), tmp_path / "off.rrd", run_id="o", footer=False) as forced:
        assert not forced.footer
    assert not _scan(tmp_path / "off.rrd")[1]  # closed, with no end-of-stream frame


def test_cut_before_first_flush_is_a_clear_error(recorded: tuple, tmp_path: Path) -> None:
    _, _, path = recorded
    cut = tmp_path / "head.rrd"
    cut.write_bytes(path.read_bytes()[:30])
    with pytest.raises(RecordingError, match="truncated"):
        load(cut)


KILL_SCRIPT = """
import sys
from recorder.rrd import RunRecorder
from runconfig import scenario
from engine.runner import run

sc = scenario.override(scenario.load("heterogeneous"), {"steps": 200000, "seed": 5})
cfg = scenario.resolve(sc)


class Loud(RunRecorder):
    def flush(self):
        super().flush()
        print("flushed", self.steps_logged, flush=True)


rec = Loud(cfg, sys.argv[1], run_id="killed", flush_steps=40, flush_seconds=1e9)
run(cfg, record=False, on_step=rec.on_step)
"""


def test_kill_9_keeps_data_up_to_last_flush(procs: Procs, tmp_path: Path) -> None:
    path = tmp_path / "killed.rrd"
    p = procs.start("recorder-kill", ["-c", KILL_SCRIPT, str(path)])

    def flushed() -> int:
        counts = [int(c) for c in re.findall(r"flushed (\d+)", p.text())]
        assert p.running(), p.text()[-2000:]
        return max(counts, default=0) >= 200 and max(counts)

    reported = wait_for(flushed, 60, "the recorder to flush 200 steps")
    os.kill(p.pid, signal.SIGKILL)
    assert p.wait(10) == -signal.SIGKILL
    rec = load(path)
    assert rec.steps >= reported
    assert rec.steps % 40 == 0 and rec.truncated
    ref = run(config(steps=rec.steps - 1, seed=5))
    assert np.array_equal(rec.x, ref.x)
    assert np.array_equal(rec.metrics, ref.metrics, equal_nan=True)


@pytest.mark.parametrize("dim", [2, 3])
def test_line_strips_built_from_numpy_are_the_sdks_own(tmp_path: Path, dim: int) -> None:
    import rerun as rr

    cfg = config(steps=5, dim=dim)
    with RunRecorder(cfg, tmp_path / "s.rrd", run_id="s") as recorder:
        sdk = rr.components.LineStrip3DBatch if dim == 3 else rr.components.LineStrip2DBatch
        rng = np.random.default_rng(dim)
        for shape in ((0, 2, dim), (1, 2, dim), (9, 2, dim), (4, 7, dim)):  # edges, trails
            strips = rng.normal(size=shape)
            ours = recorder._strip_batch(strips)
            want = sdk(strips.astype(np.float32)).as_arrow_array()
            assert ours.type == want.type and ours.equals(want), shape
            assert sdk(ours).as_arrow_array() is ours  # taken as it is, not converted again


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_the_live_stream_listens_where_it_is_told(tmp_path: Path, host: str) -> None:
    import socket

    with socket.socket() as s:  # a free port
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    live = LiveStream(serve=True, port=port, host=host)
    with RunRecorder(config(steps=5), tmp_path / "l.rrd", run_id="l", live=live) as recorder:
        want = "127.0.0.1" if host == "127.0.0.1" else socket.gethostname()
        assert recorder.url == f"rerun+http://{want}:{port}/proxy"

        # something listens on the port, from this host either way
        wait_for(lambda: port_open(port), 10, "the live stream to listen")
        listening = Path("/proc/net/tcp").read_text().lower()
        bound = "0100007f" if host == "127.0.0.1" else "00000000"  # 127.0.0.1 or 0.0.0.0
        assert f"{bound}:{port:04x} 00000000:0000 0a" in listening


def test_the_live_stream_flags_reach_the_recorder_process_as_given() -> None:
    """spawn hands its stream flags to the recorder process (``LiveStream.argv``): the
    recorder's parser makes the same stream of them."""
    from recorder.process import parse_args

    for live in (
        LiveStream(),
        LiveStream(serve=True, port=9999, host="0.0.0.0", memory="10%"),
        LiveStream(viewer="rerun+http://10.0.0.2:9876/proxy"),
        LiveStream(serve=True, memory="2.5GiB", viewer="rerun+http://10.0.0.2:9876/proxy"),
        LiveStream(serve=True, viewer="rerun+https://viewer.example:443/proxy"),
    ):
        args = parse_args(["--run-id", "a", *live.argv()])
        assert LiveStream.from_args(args) == live, live
    # a served stream's flag without --serve was ignored
    for flag, value in (("--grpc-port", "9999"), ("--serve-host", "0.0.0.0"),
                        ("--serve-memory", "1GiB")):  # fmt: skip
        args = parse_args(["--run-id", "a", flag, value])
        with pytest.raises(ValueError, match=f"{flag} go\\(es\\) with --serve"):
            LiveStream.from_args(args)


@pytest.mark.parametrize("memory", ["1GiB", "500MB", "1.5 GB", "10%", "100%", "0", "64kB"])
def test_the_served_stream_takes_rerun_s_memory_amounts(memory: str) -> None:
    LiveStream(memory=memory).check()


@pytest.mark.parametrize("memory", ["1G", "1gib", "100", "150%", "-1GB", "lots", ""])
def test_a_memory_amount_rerun_would_refuse_is_refused_first(memory: str) -> None:
    """Rerun refuses these only when the recorder opens its sinks (RuntimeError)."""
    with pytest.raises(ValueError, match="--serve-memory takes an amount such as 1GiB"):
        LiveStream(memory=memory).check()


def test_a_viewer_that_is_gone_costs_the_live_view_not_the_file(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Something listens at the viewer's URL but is no viewer (a viewer closed between the
    check and the start would be the same): Rerun fails the recorder's flush for the viewer,
    and the recording goes on, whole, with one warning."""
    with fake_viewer(lambda conn: conn.close()) as port:
        live = LiveStream(viewer=f"rerun+http://127.0.0.1:{port}/proxy")
        live.check()  # it listens
        cfg = config(steps=300)
        with caplog.at_level("WARNING", logger="recorder.rrd"):
            _, path = record_run(cfg, tmp_path / "g.rrd", "g", live=live)
    got = load(path)
    assert len(got.k) == 301 and not got.truncated
    assert np.array_equal(got.x, run(cfg).x)
    gone = [r for r in caplog.records if "the run goes on to" in r.getMessage()]
    assert len(gone) == 1, [r.getMessage() for r in caplog.records]
    # only the viewer's failures are taken so: the served stream's server failing is not one
    assert not live.names_viewer("RuntimeError: gRPC server thread shut down")
    # and the viewer's URL as typed, in capitals or with a leading zero, names the one Rerun
    # writes (it did not, and a closed viewer then stopped the run as a failure of the file)
    said = "uri: rerun+http://localhost:9876/proxy: connection refused"
    assert LiveStream(viewer="rerun+http://LOCALHOST:09876/proxy").names_viewer(said)
    assert not LiveStream(viewer="rerun+http://localhost:9877/proxy").names_viewer(said)
    assert LiveStream(viewer="rerun+http://[::1]:9876/proxy").names_viewer(
        "uri: rerun+http://[::1]:9876/proxy"
    )
    # the client's flush over a connection this process cut names no address (CI, once): the
    # viewer's only once it is cut off, never the served stream's server
    from types import SimpleNamespace

    from recorder.rrd import CUT_CLIENT_FAILED, RunRecorder

    said = f"RuntimeError: {CUT_CLIENT_FAILED}. Probably a bug in the Rerun SDK"
    for gone in (False, True):
        rec = SimpleNamespace(live=live, _viewer_gone=gone)
        assert RunRecorder._viewer_error(rec, said) is gone  # type: ignore[arg-type]
        assert not RunRecorder._viewer_error(rec, "gRPC server thread shut down")  # type: ignore[arg-type]


def test_a_viewer_that_stops_reading_is_cut_off_and_the_file_goes_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Something at the viewer's URL accepts the connection and never reads from it (a frozen
    viewer does the same): Rerun's flush waited for it without end, so the file ended where
    it stopped and an in-process run hung.  Once two waits of ``stall`` s pass in which it
    took nothing, the connection is cut, and the recording goes on, whole, with one warning;
    no second connection is made."""
    import socket

    held: list[socket.socket] = []
    with fake_viewer(held.append) as port:  # each connection kept open, never read
        live = LiveStream(viewer=f"rerun+http://127.0.0.1:{port}/proxy", stall=0.5)
        cfg = config(steps=300)
        try:
            with watchdog(120), caplog.at_level("WARNING", logger="recorder.rrd"):
                # flush often, so the run's data is well past what the socket buffers take
                _, path = record_run(cfg, tmp_path / "f.rrd", "f", live=live, flush_steps=20)
        finally:
            for c in held:
                c.close()
    got = load(path)
    assert len(got.k) == 301 and not got.truncated
    assert np.array_equal(got.x, run(cfg).x)
    said = [r.getMessage() for r in caplog.records]
    cut = [
        m for m in said if re.search(r"took nothing for 0.5 s \(.* waited \d+\.\d s\): cut off", m)
    ]
    assert len(cut) == 1 and len([m for m in said if "the run goes on to" in m]) == 1, said
    assert len(held) == 1  # cut off for good: Rerun's client did not connect again


def test_a_viewer_s_progress_is_what_it_has_taken() -> None:
    """What tells a viewer that stopped reading from one on a slow link (or a flush slow for
    the file's disk): the bytes it has taken, which stop once the buffers between are full
    and grow again as it reads.  Checked on this process's own connection to its address."""
    import socket

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(4)
        port = srv.getsockname()[1]
        # the IPv4 address mapped into IPv6, as a dual-stack socket names its peer
        live = LiveStream(viewer=f"rerun+http://[0:0:0:0:0:ffff:7f00:1]:{port}/proxy")
        assert live.viewer_progress() is None  # no connection to it: nothing to tell
        with socket.create_connection(("127.0.0.1", port)) as c:
            peer, _ = srv.accept()
            with peer:
                c.setblocking(False)
                with contextlib.suppress(BlockingIOError):
                    while True:  # until every buffer between is full: a viewer not reading
                        c.send(b"x" * 65536)
                first = wait_for(live.viewer_progress, 5, "the bytes taken")
                wait_for(lambda: live.viewer_progress() == first, 5, "no more taken")
                assert len(live.viewer_sockets()) == 1  # one connection, seen once
                peer.settimeout(5)
                peer.recv(1 << 20)  # it reads: it takes more
                wait_for(lambda: live.viewer_progress() > first, 5, "more taken")
    # Rerun writes an address in short: the full IPv6 form names the same viewer
    v6 = LiveStream(viewer="rerun+http://[0:0:0:0:0:0:0:1]:9876/proxy")
    assert v6.names_viewer("uri: rerun+http://[::1]:9876/proxy")


def test_a_viewer_frozen_before_the_run_does_not_hold_up_its_end(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A real viewer (Rerun's CLI) stopped with SIGSTOP: a short run's data all fits in the
    buffers, so every flush ends, and Rerun's disconnect at the close waited for the viewer's
    answer without end.  The close now waits past it as a flush does."""
    from procs import open_viewer

    port = free_port()
    with watchdog(120), open_viewer(tmp_path / "seen.rrd", port) as viewer:
        os.kill(viewer.pid, signal.SIGSTOP)
        try:
            live = LiveStream(viewer=f"rerun+http://127.0.0.1:{port}/proxy", stall=0.5)
            cfg = config(steps=30)
            with caplog.at_level("WARNING", logger="recorder.rrd"):
                _, path = record_run(cfg, tmp_path / "z.rrd", "z", live=live)
        finally:
            os.kill(viewer.pid, signal.SIGCONT)
    got = load(path)
    assert len(got.k) == 31 and not got.truncated
    said = [r.getMessage() for r in caplog.records]
    assert any(
        re.search(r"took nothing for 0.5 s \(.* waited \d+\.\d s\): cut off", m) for m in said
    )


@contextlib.contextmanager
def fake_viewer(on_accept: Callable[[Any], object]) -> Iterator[int]:
    """Something listening at a viewer's address (its port yielded) that is no viewer: each
    connection it accepts goes to ``on_accept`` (close it, or keep it and never read)."""
    import socket
    import threading

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(16)

        def accept() -> None:
            with contextlib.suppress(OSError):  # (the listening socket closed: the end)
                while True:
                    on_accept(srv.accept()[0])

        threading.Thread(target=accept, daemon=True).start()
        yield srv.getsockname()[1]


@contextlib.contextmanager
def watchdog(seconds: float) -> Iterator[None]:
    """Fail the test process with every thread's traceback if the block takes longer than
    ``seconds``: a hang in Rerun (what these tests guard against) would otherwise hold the
    suite until CI's own limit."""
    import faulthandler

    faulthandler.dump_traceback_later(seconds, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def test_an_ipv6_serve_host_is_bracketed_for_rerun(tmp_path: Path) -> None:
    """``--serve --serve-host ::1`` passed the checks and the recorder then died on Rerun's
    "invalid socket address syntax": Rerun binds ``[::1]``, not ``::1``."""
    from runconfig.stream import bracketed, stream_url

    assert bracketed("::1") == "[::1]" and bracketed("127.0.0.1") == "127.0.0.1"
    assert stream_url("::1", 9999) == "rerun+http://[::1]:9999/proxy"
    live = LiveStream(serve=True, host="::1", port=free_port(), memory="10MB")
    live.check()
    _, path = record_run(config(steps=20), tmp_path / "v6.rrd", "v6", live=live)
    assert len(load(path).k) == 21


def test_a_serve_host_that_is_no_address_is_refused(tmp_path: Path) -> None:
    import logging

    from protocol.config import ConfigError
    from recorder.process import RecorderProcess, parse_args

    args = parse_args(
        ["--run-id", "h", "--record-dir", str(tmp_path), "--serve", "--serve-host", "far"]
    )
    with pytest.raises(ConfigError, match="--serve-host must be an IP address"):
        RecorderProcess(args, logging.getLogger("h"))


def test_the_final_heatmap_is_in_the_file_when_the_last_flush_came_before_close(
    tmp_path: Path,
) -> None:
    """close() logged the final heatmap only if rows were still buffered, or if one had been
    logged before: a short run whose last step happened to be flushed on its own (every
    flush here) had none in the file."""
    from rerun.chunk import RrdReader

    cfg = config(steps=100)
    path = tmp_path / "h.rrd"
    recorder = RunRecorder(cfg, path, run_id="h", flush_seconds=0.0)
    run(cfg, on_step=recorder.on_step)
    recorder.close()
    entities = {ch.entity_path for ch in RrdReader(path).stream()}
    assert "/separation/error" in entities


def test_a_recording_too_large_to_review_here_is_one_line_and_joiners_are_honest(
    tmp_path: Path,
) -> None:
    """A joiner with id 9,999 makes 10,000 slots: (steps, 10^4, 10^4) arrays of d and dhat
    that numpy would fill until the kernel killed review. It is refused, saying why; and an
    agent beyond the configuration's n is honest (as the world makes it), not "unknown"."""
    from recorder import readback

    with pytest.raises(RecordingError, match=r"GiB \(300 steps, ids up to 9999\)"):
        readback._check_room(tmp_path / "big.rrd", 300, 10_000, 2)
    readback._check_room(tmp_path / "small.rrd", 300, 30, 2)  # fits: nothing said
    cfg = config(steps=5)
    rec = load(record_run(cfg, tmp_path / "r.rrd", "r")[1])
    joined = dataclasses.replace(rec, x=np.full((rec.steps, cfg.n + 3, 2), np.nan))
    assert joined.roles == [*rec.roles, "honest", "honest", "honest"]


def test_a_flush_interrupted_by_ctrl_c_sends_no_entity_a_step_twice(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C in an in-process run can land inside a flush: the close sent the whole batch
    again, so the entities sent before the interrupt had those steps twice."""
    from collections import Counter

    from rerun.chunk import RrdReader

    from recorder.readback import _read_chunks

    cfg = config(steps=60)
    path = tmp_path / "i.rrd"
    recorder = RunRecorder(cfg, path, run_id="i", flush_steps=25, flush_seconds=1e9)
    real, calls = RunRecorder._send_edges, []

    def edges_then_ctrl_c(self: RunRecorder, b: object) -> None:
        calls.append(1)
        if len(calls) == 2:  # the second flush, after metrics, d, agents and pins went out
            raise KeyboardInterrupt
        real(self, b)

    monkeypatch.setattr(RunRecorder, "_send_edges", edges_then_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, on_step=recorder.on_step)
    recorder.close()  # as the in-process runner's finally does
    monkeypatch.undo()
    plain = config(steps=49)  # steps 0-49 uninterrupted: the same two batches of 25
    with RunRecorder(plain, tmp_path / "p.rrd", run_id="p", flush_steps=25) as whole:
        run(plain, on_step=whole.on_step)

    def rows(at: Path) -> Counter[tuple[str, int]]:
        out: Counter[tuple[str, int]] = Counter()
        for entity, batch in _read_chunks(at):
            if "step" in batch.schema.names:
                for k in batch.column("step").to_numpy(zero_copy_only=False):
                    out[(entity, int(k))] += 1
        return out

    assert len(calls) == 3  # the interrupted batch's edges were sent at the close
    got, want = rows(path), rows(tmp_path / "p.rrd")
    assert {k for _, k in got} == set(range(50))  # nothing lost
    assert got == want, sorted((got - want).items())[:5]  # and nothing twice
    assert "/separation/error" in {ch.entity_path for ch in RrdReader(path).stream()}


def test_the_trust_series_are_named_and_coloured_as_the_d_series(tmp_path: Path) -> None:
    """``/agents/trust`` had no series names nor colours: in the viewer its lines were
    unlabelled, where ``/agents/d``'s are "d i->j" in the role's colour."""
    from recorder.readback import _read_chunks

    cfg = config(steps=20)
    cfg = dataclasses.replace(
        cfg, agents=tuple(dataclasses.replace(a, trust=True) for a in cfg.agents)
    )
    _, path = record_run(cfg, tmp_path / "tr.rrd", "tr")
    style = {
        entity: (batch.column("SeriesLines:names").to_pylist()[0],
                 batch.column("SeriesLines:colors").to_pylist()[0])
        for entity, batch in _read_chunks(path)
        if "SeriesLines:names" in batch.schema.names
    }  # fmt: skip
    names, colors = style["/agents/trust"]
    d_names, d_colors = style["/agents/d"]
    assert names == [n.replace("d ", "w ", 1) for n in d_names] and colors == d_colors
    assert names[:2] == ["w 0->1", "w 0->2"] and len(names) == cfg.n * (cfg.n - 1)
