"""Record an in-process run (``tools/spawn.py --in-process``) into one Rerun recording."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import world.runner as runner
from protocol.config import RunConfig
from recorder.rrd import RunRecorder
from world.runner import RunResult, StepState


def record_run(
    config: RunConfig,
    path: str | Path | None = None,
    run_id: str | None = None,
    *,
    serve: bool = False,
    record: bool = True,
    **recorder_options: Any,
) -> tuple[RunResult, Path]:
    """Run ``config`` in-process while recording it; returns (result, recording path).

    ``path`` defaults to ``runs/<run_id>.rrd``; ``serve`` also streams to a live viewer;
    ``recorder_options`` go to :class:`recorder.rrd.RunRecorder`.  The file is closed cleanly
    (footer written) even if the run raises.
    """
    recorder = RunRecorder(config, path, run_id=run_id, serve=serve, **recorder_options)
    try:
        with _runner_metrics() as latest:

            def on_step(state: StepState) -> None:
                # the runner computed this step's metrics with step_metrics just before
                # calling on_step: reuse them instead of computing them a second time
                met = getattr(state, "metrics", None)
                if met is None and latest:
                    met = latest[-1].as_tuple()
                recorder.log_step(
                    state.k,
                    state.t,
                    range(state.x.shape[0]),
                    state.x,
                    state.v,
                    state.pins,
                    state.d,
                    state.dhat,
                    s=state.s,
                    dist=state.dist,
                    metrics=met,
                )
                latest.clear()

            result = runner.run(config, record=record, on_step=on_step)
    finally:
        recorder.close()
    return result, recorder.path


@contextmanager
def _runner_metrics() -> Iterator[list[Any]]:
    """Keep the StepMetrics the in-process runner computes, while the context is open.

    ``world.runner.StepState`` does not carry the step's metrics (yet); the runner computes
    them with ``world.metrics.step_metrics`` right before ``on_step``, so wrap that name in the
    runner's module and hand the result over.  Restored on exit.
    """
    original = runner.step_metrics
    latest: list[Any] = []

    def keep(*args: Any, **kwargs: Any) -> Any:
        met = original(*args, **kwargs)
        latest.append(met)
        return met

    runner.step_metrics = keep
    try:
        yield latest
    finally:
        runner.step_metrics = original


def measure_overhead(
    config: RunConfig, repeats: int = 3, directory: str | Path | None = None
) -> dict[str, float]:
    """In-process steps per second without and with recording (best of ``repeats``, interleaved).

    Returns ``plain``, ``recorded`` (steps/s) and ``overhead`` (fraction: recorded wall time /
    plain wall time - 1).  For ``tools/bench.py``; recordings go to a temporary directory.
    """
    import tempfile
    import time

    steps = max(config.steps, 1)
    plain, recorded = float("inf"), float("inf")
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        runner.run(config, record=False)  # warm up
        for i in range(repeats):
            t0 = time.perf_counter()
            runner.run(config)
            plain = min(plain, time.perf_counter() - t0)
            t0 = time.perf_counter()
            record_run(config, Path(tmp) / f"bench-{i}.rrd", f"bench-{i}")
            recorded = min(recorded, time.perf_counter() - t0)
    return {"plain": steps / plain, "recorded": steps / recorded, "overhead": recorded / plain - 1}
