"""Zenoh key expressions of a run, defined once.  Everything lives under ``flock/<run_id>/``.

| key | publisher | subscribers |
|---|---|---|
| ``flock/<run>/beacon/<id>`` | world | agent ``id`` only |
| ``flock/<run>/command/<id>`` | agent ``id`` | world only |
| ``flock/<run>/telemetry/<id>`` | agent ``id`` | recorder (never an agent) |
| ``flock/<run>/state`` | world | recorder (the true state: positions, velocities) |
| ``flock/<run>/progress`` | world | spawn (step and graph statistics, ~10 Hz) |
| ``flock/<run>/lifecycle/start`` | world | recorder |
| ``flock/<run>/lifecycle/end`` | world | recorder, spawn |
| ``flock/<run>/summary`` | recorder | spawn |
| ``flock/<run>/join/<id>`` | world (queryable on ``join/*``) | agent ``id`` (get) |
| ``flock/<run>/join/auto`` | world (queryable on ``join/*``) | agents with ``--id auto`` (get) |
| ``flock/<run>/presence/agent/<id>`` | agent ``id`` (liveliness token) | world |
| ``flock/<run>/presence/world`` | world (liveliness token) | agents, recorder |
| ``flock/<run>/presence/recorder`` | recorder (liveliness token) | world |
"""

from __future__ import annotations

import re

PREFIX = "flock"
RUN_ID_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def check_run_id(run_id: str) -> str:
    """A run id is 1-64 characters of letters, digits, '_', '.', '-' (no key separators), not
    dots alone (the id names the run's files: ``runs/..rrd`` would be a hidden file)."""
    if not RUN_ID_RE.fullmatch(run_id) or not run_id.strip("."):  # fullmatch: no final newline
        raise ValueError(
            f"invalid run id {run_id!r}: use 1-64 letters, digits, '_', '.' or '-', not dots alone"
        )
    return run_id


class Keys:
    """The key expressions of one run."""

    def __init__(self, run_id: str) -> None:
        self.run_id = check_run_id(run_id)
        self.root = f"{PREFIX}/{run_id}"
        self.state = f"{self.root}/state"
        self.progress = f"{self.root}/progress"
        self.start = f"{self.root}/lifecycle/start"
        self.end = f"{self.root}/lifecycle/end"
        self.lifecycle_all = f"{self.root}/lifecycle/*"
        self.summary = f"{self.root}/summary"
        self.join_all = f"{self.root}/join/*"  # the world's queryable
        self.join_auto = f"{self.root}/join/auto"  # --id auto: the lowest free id
        self.beacon_all = f"{self.root}/beacon/*"  # the world's puts (the ACL grants it)
        self.command_all = f"{self.root}/command/*"
        self.telemetry_all = f"{self.root}/telemetry/*"
        self.agent_presence_all = f"{self.root}/presence/agent/*"
        self.world_presence = f"{self.root}/presence/world"
        self.recorder_presence = f"{self.root}/presence/recorder"

    def join(self, i: int | None) -> str:
        """Where agent ``i`` asks to join (``join/<i>``, so the router's ACL can refuse
        another agent's query for it); None: ``join/auto``."""
        return self.join_auto if i is None else f"{self.root}/join/{i}"

    def beacon(self, i: int) -> str:
        return f"{self.root}/beacon/{i}"

    def command(self, i: int) -> str:
        return f"{self.root}/command/{i}"

    def telemetry(self, i: int) -> str:
        return f"{self.root}/telemetry/{i}"

    def agent_presence(self, i: int) -> str:
        return f"{self.root}/presence/agent/{i}"

    @staticmethod
    def last_id(key: str) -> int | None:
        """The trailing agent id of a key such as ``.../command/3``; None unless canonical."""
        tail = str(key).rsplit("/", 1)[-1]
        if not (tail.isascii() and tail.isdigit()) or len(tail) > 9 or str(int(tail)) != tail:
            return None
        return int(tail)
