"""docs/protocol.md is enough to join: an agent written from it alone takes part in a real run.

``tests/foreign_agent.py`` imports nothing from this project (checked here): it speaks the wire
with ``zenoh`` and ``msgpack`` only and reimplements the law of docs/model.md in plain Python.
It joins a real run (router, world, recorder, one ordinary agent) with ``--id auto``; the run
must end cleanly with no missed step, the beacons it got must hold what the document promises
(and agree with the world's own trace), and its commands must be the law's.
"""

from __future__ import annotations

import ast
import json
import sys
import threading

import msgpack
import numpy as np
from procs import ROOT, Procs, Watch, wait_for

from agent.law import Agent
from protocol import messages as m
from protocol.config import AgentParams, WorldParams
from protocol.observation import Observation
from runconfig import draws, scenario

FOREIGN = ROOT / "tests" / "foreign_agent.py"
STEPS = 300
RUN = "foreign"
SCEN = ("--n", "2", "--seed", "1", "--steps", str(STEPS))  # seed 1: the two start in range
BEACON_FIELDS = {"v", "type", "step", "id", "x", "vel", "pinned", "nb", "nx", "nv", "bx", "bv"}


def test_foreign_agent_imports_only_zenoh_msgpack_and_the_stdlib() -> None:
    tree = ast.parse(FOREIGN.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "no relative imports"
            names.add(node.module.split(".")[0])
    foreign = names - set(sys.stdlib_module_names) - {"zenoh", "msgpack"}
    assert not foreign, f"the foreign agent imports {sorted(foreign)}"


def test_an_agent_written_from_the_protocol_doc_joins_a_real_run(procs: Procs, router: str) -> None:
    # long on purpose: one real run, then every promise of the document checked against it
    sc = scenario.override(scenario.load("heterogeneous"), {"n": 2, "seed": 1, "steps": STEPS})
    cfg = scenario.resolve(sc)
    params = draws.params_for(sc, cfg, 1)
    trace = procs.tmp / "trace.npz"
    log = procs.tmp / "foreign.jsonl"
    common = ["--run-id", RUN, "--connect", router]
    watch = Watch(router, RUN)
    summary: list[dict] = []
    got_summary = threading.Event()

    def on_summary(sample) -> None:
        summary.append(m.decode_summary(sample.payload.to_bytes()))
        got_summary.set()

    sub = watch.session.declare_subscriber(watch.keys.summary, on_summary)
    try:
        rec = procs.start(
            "recorder",
            ["-m", "recorder", *common, "--out", str(procs.tmp / "run.rrd"), *SCEN],
        )
        w = procs.start(
            "world",
            ["-m", "world", *common, "--expect", "2", "--wait-recorder", "--trace", str(trace)]
            + list(SCEN),
        )
        native = procs.start("agent 0", ["-m", "agent", *common, "--id", "0", *SCEN])
        wait_for(lambda: "agent 0 joined" in w.text() or not w.running(), 60, "agent 0 to join")
        foreign = procs.start(
            "foreign agent",
            [
                str(FOREIGN),
                *common,
                "--id",
                "auto",
                "--log",
                str(log),
            ],
        )
        assert w.wait(120) == 0, w.text()[-3000:]
        assert foreign.wait(10) == 0, foreign.text()[-2000:]
        assert native.wait(10) == 0, native.text()[-2000:]
        assert rec.wait(30) == 0, rec.text()[-2000:]
        wait_for(lambda: watch.end is not None, 10, "the world's lifecycle end")
        wait_for(got_summary.is_set, 10, "the recorder's summary")
    finally:
        sub.undeclare()
        watch.close()

    # the run: complete, nobody missed a step, nothing refused, both agents in from step 0
    end = watch.end
    assert end["reason"] == "done" and end["step"] == STEPS
    stats = end["stats"]
    assert stats["missed"] == 0 and stats["dropped"] == [] and stats["left"] == []
    assert stats["rejected"] == 0
    assert sorted(map(tuple, stats["joined"])) == [(0, 0), (1, 0)]
    assert "foreign agent joined run foreign as agent 1" in foreign.text()
    # the recorder took the foreign agent's telemetry: none missing, none refused
    assert summary[0]["rejected"] == 0 and summary[0]["telemetry_missing"] == 0
    assert summary[0]["steps"] == STEPS

    events = [json.loads(line) for line in log.read_text().splitlines()]
    reply = events[0]["join_reply"]
    assert reply["ok"] is True and reply["id"] == 1 and reply["reason"] == ""
    assert isinstance(reply["nonce"], str) and isinstance(reply["step"], int)
    # everything it ran with came in the reply: no scenario, no --params, no random generator
    assert reply["params"] == params.to_dict() and reply["world"] == cfg.world.to_dict()
    assert (reply["role"], reply["adversary"], reply["seed"]) == ("honest", {}, cfg.seed)
    steps = [e for e in events if "beacon" in e]
    assert [e["beacon"]["step"] for e in steps] == list(range(STEPS))  # every step, once
    assert events[-1]["end"] == {
        "v": m.VERSION,
        "type": "end",
        "step": STEPS,
        "id": 1,
        "reason": "done",
    }

    # every beacon holds the fields the document promises, with their types
    tr = np.load(trace)
    for e in steps:
        b = e["beacon"]
        k = b["step"]
        assert set(b) == BEACON_FIELDS
        assert b["v"] == m.VERSION and b["type"] == "beacon" and b["id"] == 1
        assert isinstance(b["pinned"], bool)
        for vec in [b["x"], b["vel"], *b["nx"], *b["nv"]]:
            assert len(vec) == 2 and all(isinstance(c, float) for c in vec)
        assert b["nb"] in ([], [0]) and len(b["nx"]) == len(b["nv"]) == len(b["nb"])
        # and what they hold is the world's true state at the start of step k
        assert b["x"] == tr["x"][k, 1].tolist() and b["vel"] == tr["v"][k, 1].tolist()
        assert b["pinned"] == bool(tr["pins"][k, 1])
        if b["nb"]:
            assert b["nx"] == [tr["x"][k, 0].tolist()] and b["nv"] == [tr["v"][k, 0].tolist()]
        else:  # not sensed: out of agent 1's range
            assert np.linalg.norm(tr["x"][k, 0] - tr["x"][k, 1]) >= params.r
    assert steps[0]["beacon"]["nb"] == [0]  # the law has a neighbour to work with

    # its commands are the law's, bit for bit (docs/model.md gives the evaluation order) ...
    law = Agent(1, params, cfg.world.ts)
    for e in steps:
        b = e["beacon"]
        nb = b["nb"]
        obs = Observation(
            step=b["step"],
            x=np.array(b["x"]),
            v=np.array(b["vel"]),
            pinned=b["pinned"],
            ids=nb,
            xs=np.array(b["nx"], dtype=float).reshape(len(nb), 2),
            vs=np.array(b["nv"], dtype=float).reshape(len(nb), 2),
        )
        u = law.step(obs)
        assert e["u"] == u
        tel = e["telemetry"]
        assert tel["step"] == b["step"] + 1 and tel["nb"] == sorted(law.d)
        assert tel["d"] == [law.d[j] for j in tel["nb"]]
        assert tel["dhat"] == [law.dhat[j] for j in tel["nb"]]
    # ... and the world integrated them (model step 8; v_max = 5 m/s never binds here)
    us = np.array([e["u"] for e in steps])
    v_next = tr["v"][:STEPS, 1] + cfg.world.ts * us
    assert np.all(np.linalg.norm(v_next, axis=1) < cfg.world.v_max)
    assert np.array_equal(tr["v"][1:, 1], v_next)


def test_the_worked_example_of_the_doc_is_what_the_code_sends() -> None:
    doc = (ROOT / "docs" / "protocol.md").read_text()
    section = doc.split("## 10. Worked example", 1)[1].split("## 11.", 1)[0]
    blocks = [b.split("```", 1)[0] for b in section.split("```\n")[1::2]]
    beacon_hex, command_hex = (bytes.fromhex(" ".join(b.split())) for b in blocks[:2])
    x, v, xs, vs = [1.5, -2.0], [0.25, 0.0], [[7.5, 6.0]], [[0.0, 0.5]]
    assert beacon_hex == m.beacon(3, 1, x, v, True, [0], xs, vs)
    law = Agent(1, AgentParams(), 0.02)
    u = law.step(Observation(3, np.array(x), np.array(v), True, [0], np.array(xs), np.array(vs)))
    assert command_hex == m.command(3, 1, u)
    assert law.d == {0: 10.0} and law.dhat == {0: 10.0}
    join_block = blocks[2]
    rows = [line.split("  ")[0] for line in join_block.strip().splitlines() if line.strip()]
    assert bytes.fromhex(" ".join(rows)) == m.join(None, None, "3f2a")
    reply_block = section.split("```json\n", 1)[1].split("```", 1)[0]
    spec = m.agent_spec(AgentParams().to_dict(), WorldParams().to_dict(), "honest", {}, 0)
    sent = m.join_reply(True, 1, "3f2a", 0, "", spec)
    assert json.loads(reply_block) == msgpack.unpackb(sent)
    assert f"({len(sent)} bytes;" in section
