"""Record an in-process run (``tools/spawn.py --in-process``) into one Rerun recording."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import engine.runner as runner
from engine import run_function
from engine.runner import RunResult
from recorder.rrd import RunRecorder
from runconfig.run import RunConfig


class Interrupted(Exception):
    """Ctrl-C (KeyboardInterrupt) during :func:`record_run`: the recording is closed cleanly,
    with the ``steps`` logged so far, at ``path``."""

    def __init__(self, steps: int, path: Path, last: int | None = None) -> None:
        # states, not steps: with --record-every, 0, 10, ... (review counts K, not K + 1)
        said = f"after step {last} ({steps} states recorded)" if steps else "before any step"
        super().__init__(f"interrupted {said}")
        self.steps, self.path = steps, path


def record_run(
    config: RunConfig,
    path: str | Path | None = None,
    run_id: str | None = None,
    *,
    record: bool = True,
    engine: str = "reference",
    run_options: dict[str, Any] | None = None,
    **recorder_options: Any,
) -> tuple[RunResult, Path]:
    """Run ``config`` in-process while recording it; returns (result, recording path).

    ``path`` defaults to ``runs/<run_id>.rrd``; ``recorder_options`` (``live``: live viewers)
    go to :class:`recorder.rrd.RunRecorder`; ``engine`` is one of
    ``engine.ENGINES`` (``batch``: the batched engine, the same numbers) and ``run_options``
    more keywords for its ``run`` (the batch engine's ``progress``, ``memory_limit``).
    The file is closed cleanly (footer written) even if the run raises; a Ctrl-C raises
    :class:`Interrupted` once it is.
    """
    # a Ctrl-C before this returns is a plain KeyboardInterrupt: no recording to speak of yet
    recorder = RunRecorder(config, path, run_id=run_id, **recorder_options)
    try:
        run = runner.run if engine == "reference" else run_function(engine)
        result = run(config, record=record, on_step=recorder.on_step, **(run_options or {}))
    except KeyboardInterrupt:  # (closed by the finally before this reaches the caller)
        raise Interrupted(recorder.steps_logged, recorder.path, recorder.last_step) from None
    except MemoryError as e:  # the caller says what the recording holds: steps_logged
        e.steps_logged = recorder.steps_logged  # type: ignore[attr-defined]
        e.last_step = recorder.last_step  # type: ignore[attr-defined]
        raise
    finally:
        recorder.close()
    return result, recorder.path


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
