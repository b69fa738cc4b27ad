"""The world's membership rules (world/membership.py), without processes: joins, tokens,
departures, the router's outages and misses (docs/protocol.md, sections 5, 6, 7 and 12); and
both ends of the join and of a step's wait, with stand-ins for the Zenoh session."""

from __future__ import annotations

import pytest

from protocol.keys import Keys
from world.membership import Membership


def joined(m: Membership, *ids: int) -> None:
    """Agents that joined with their own ids and showed their tokens."""
    for i in ids:
        assert m.join(i, f"n{i}", None, 0.0).ok
        m.token_up(i)


def test_auto_takes_the_lowest_free_id_and_a_retry_gets_the_same() -> None:
    m = Membership()
    joined(m, 0, 2)
    a = m.join(None, "x", None, 1.0)
    assert (a.ok, a.id, a.new) == (True, 1, True)
    again = m.join(None, "x", None, 2.0)
    assert (again.ok, again.id, again.new) == (True, 1, False)
    assert m.join(None, "y", None, 2.0).id == 3
    fixed = m.join(4, "z", 12.5, 2.0)
    assert fixed.ok and m.join(4, "z", 12.5, 3.0).ok  # the same nonce again: idempotent
    assert m.r_of == {4: 12.5}


def test_a_taken_or_dropped_id_is_refused_and_the_end_refuses_all() -> None:
    m = Membership()
    joined(m, 3)
    taken = m.join(3, "impostor", None, 0.0)
    assert not taken.ok and taken.reason == "id 3 is already taken by a live agent"
    m.drop(3)
    m.vanish(3, in_flock=True)
    again = m.join(3, "n3", None, 0.0)
    assert not again.ok and again.reason == "id 3 was dropped from this run"
    assert m.join(None, "x", None, 0.0).id == 0  # auto skips nothing but live and dropped
    auto = m.join(None, "y", None, 0.0)  # id 1, then dropped while its join is retried
    m.token_up(auto.id)
    m.drop(auto.id)
    retry = m.join(None, "y", None, 1.0)
    assert not retry.ok and retry.reason == f"id {auto.id} was dropped from this run"
    m.ended = True
    assert m.join(None, "late", None, 0.0).reason == "the run is over"


def test_limits_on_ids_and_on_joins_waiting_for_their_token() -> None:
    m = Membership(max_pending=2, max_agents=3)
    assert m.join(None, "a", None, 0.0).ok and m.join(None, "b", None, 0.0).ok
    assert m.join(None, "c", None, 0.0).reason == "too many joins waiting for their token"
    m.token_up(0)
    m.token_up(1)
    assert m.join(None, "c", None, 0.0).id == 2
    m.token_up(2)
    assert m.join(None, "d", None, 0.0).reason == "no free id"


def test_ready_needs_join_and_token_and_an_unseen_token_expires() -> None:
    m = Membership(join_grace=10.0)
    assert m.join(0, "a", None, 0.0).ok and m.join(1, "b", None, 0.0).ok
    m.token_up(0)
    m.token_up(5)  # a token without a join is not enough
    assert m.ready() == {0}
    assert m.expire(5.0) == []
    assert m.expire(10.5) == [1]
    assert m.join(1, "c", None, 11.0).ok  # the id is free again


def test_entering_and_leaving_between_steps() -> None:
    m = Membership()
    joined(m, 0, 1, 2)
    leaving, entering = m.changes(set())
    assert (leaving, entering) == ([], [0, 1, 2])
    assert m.vanish(1, in_flock=True)
    assert m.join(None, "x", None, 0.0).id == 1  # its id is free at once
    leaving, entering = m.changes({0, 1, 2})
    assert (leaving, entering) == ([1], [])
    assert not m.vanish(7, in_flock=False)  # never in the flock: nothing to remove
    assert m.to_remove == set()


def test_misses_in_a_row_drop_and_an_answer_resets() -> None:
    m = Membership(max_misses=3)
    joined(m, 0)
    m.changes(set())
    assert not m.missed(0) and not m.missed(0)
    m.answered(0)
    assert not m.missed(0) and not m.missed(0)
    assert m.missed(0)  # the third in a row
    m.drop(0)
    assert m.to_remove == {0} and m.dropped == {0}
    assert m.changes({0}) == ([0], [])  # leaves, and is not admitted again
    assert m.changes(set()) == ([], [])


def test_the_router_going_suspends_instead_of_removing() -> None:
    m = Membership()
    joined(m, 0, 1)
    gen = m.token_gen[0]
    assert m.suspend(0) and not m.suspend(1)  # the first one is the one to log
    assert m.link_epoch == 2
    assert not m.still_gone(0, gen)  # taken for the router's: not a vanish
    m.token_up(0)  # agent 0's token came back with the router
    assert m.suspended == {1}
    assert m.resume() == [1]  # agent 1's did not: gone for real
    assert m.suspended == set()
    gen0 = m.token_gen[0]
    assert m.still_gone(0, gen0)
    m.token_up(0)
    assert not m.still_gone(0, gen0)  # a newer token is up


def test_the_world_waits_for_the_agents_still_expected_when_one_vanished_after_answering() -> None:
    """Agent 0 answers and then vanishes: the step still waits for agent 2, instead of
    ending on a count that included agent 0's command (and counting 2 as missing)."""
    import logging
    from types import SimpleNamespace

    from protocol import messages as msg
    from world.process import WorldProcess, parse_args

    world = WorldProcess(parse_args(["--run-id", "t", "--n", "3"]), logging.getLogger("t"))
    world.k, world.expect = 4, {0, 1, 2}

    def command(i: int) -> None:
        payload = SimpleNamespace(to_bytes=lambda: msg.command(4, i, [0.0, 0.0]))
        world.on_command(SimpleNamespace(key_expr=Keys("t").command(i), payload=payload))

    command(0)
    with world.lock:
        world._vanish(0)
    command(1)
    assert not world.all_in.is_set()  # 2 of 2 counted before; agent 2 has not answered
    command(2)
    assert world.all_in.is_set()
    assert world.expect == {1, 2} and sorted(world.cmds) == [0, 1, 2]


def test_a_join_retried_with_another_range_is_told_the_range_it_is_sensed_with() -> None:
    """A retry (same nonce) is the same answer again: the world keeps sensing with the first
    join's r, so the reply gives that r, not the retry's."""
    import logging
    from types import SimpleNamespace

    from protocol import messages as msg
    from world.process import WorldProcess, parse_args

    world = WorldProcess(parse_args(["--run-id", "t", "--n", "3"]), logging.getLogger("t"))
    key = Keys("t").join(2)

    def ask(r: float) -> dict:
        replies: list[bytes] = []
        payload = SimpleNamespace(to_bytes=lambda: msg.join(2, r, "same"))
        query = SimpleNamespace(key_expr=key, payload=payload,
                                reply=lambda _k, body, **_q: replies.append(body))  # fmt: skip
        world.on_join(query)
        return msg.decode_join_reply(replies[0])

    first, again = ask(12.5), ask(30.0)
    assert first["ok"] and again["ok"] and first["id"] == again["id"] == 2
    assert first["params"]["r"] == again["params"]["r"] == 12.5
    assert world.members.r_of == {2: 12.5}


def test_an_agent_says_why_a_join_reply_for_its_nonce_is_unusable() -> None:
    """A refusal without a reason was a KeyError traceback; an admission with parameters the
    agent cannot run was rejected and asked for again until "no world answered" (the world
    gives the same answer to the same nonce)."""
    import logging
    from types import SimpleNamespace

    import msgpack

    from agent.process import AgentProcess, parse_args
    from protocol import messages as msg
    from protocol.config import AgentParams, WorldParams

    def join_with(answer: dict) -> str:
        agent = AgentProcess(parse_args(["--run-id", "t", "--id", "2", "--join-timeout", "3"]),
                             logging.getLogger("t"))  # fmt: skip
        asked: list[str] = []

        def get(key: str, payload: bytes, timeout: float) -> list:
            asked.append(key)
            nonce = msgpack.unpackb(payload)["nonce"]
            body = msgpack.packb({"v": msg.VERSION, "type": "join_reply", "nonce": nonce,
                                  **answer})  # fmt: skip
            return [SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(
                to_bytes=lambda: body)))]  # fmt: skip

        with pytest.raises(SystemExit) as e:
            agent.join(SimpleNamespace(get=get))
        assert asked == [Keys("t").join(2)]  # once: no retry of an answer that stands
        return str(e.value)

    assert join_with({"ok": False}) == (
        "agent: the world refused to let us join: (no reason given)"
    )
    assert join_with({"ok": False, "reason": "id 2 is taken"}).endswith(": id 2 is taken")
    params = {**AgentParams().to_dict(), "k_new": 1.0}  # a parameter of a later version
    spec = msg.agent_spec(params, WorldParams().to_dict(), "honest", {}, 0)
    why = join_with({"ok": True, "id": 2, "step": 0, **spec})
    assert "cannot run" in why and "k_new" in why and "version" in why


def test_an_agent_that_remembers_thousands_of_neighbours_sends_telemetry_a_recorder_takes() -> None:
    """50 steps of 5,000 remembered neighbours with trust made one message over the 4 MiB a
    receiver refuses; the agent now sends once its entries hold TELEMETRY_CELLS pairs."""
    import logging
    from types import SimpleNamespace

    from agent.process import AgentProcess, parse_args
    from protocol import messages as msg
    from protocol.config import AgentParams

    agent = AgentProcess(parse_args(["--run-id", "t", "--id", "0"]), logging.getLogger("t"))
    agent.id = 0
    sent: list[bytes] = []
    agent.tel_pub = SimpleNamespace(put=sent.append)
    many = {j: 10.0 + j / 7 for j in range(1, 5001)}
    agent.law = SimpleNamespace(d=many, dhat=many, w={j: 0.5 for j in many}, params=AgentParams())
    for k in range(120):
        agent.buffer_telemetry(k + 1, 0.0)  # no time passes: only the size flushes
        agent.steps_done += 1
    agent.flush_telemetry()
    steps = []
    for payload in sent:
        assert len(payload) <= msg.MAX_BYTES
        steps += [e["step"] for e in msg.decode_telemetry_any(payload, 0)]
    assert steps == list(range(1, 121))  # every step, once, in order
    assert len(sent) >= 10


def bare_world(*argv: str):  # noqa: ANN201 - a WorldProcess with agents 0, 1 and no session
    import logging
    from types import SimpleNamespace

    from world.process import StateOut, WorldProcess, parse_args

    w = WorldProcess(parse_args(["--run-id", "r", "--n", "2", *argv]), logging.getLogger("t"))
    cfg = w.config
    for i in (0, 1):
        w.members.join(i, f"n{i}", None, 0.0)
        w.members.token_up(i)
        w.world.add(i, cfg.x0[i], cfg.v0[i], cfg.agents[i].r)
    sink = SimpleNamespace(put=lambda _b: None, undeclare=lambda: None)
    w.beacon_pub = {0: sink, 1: sink}
    w.states_out, w.progress_pub, w.progress_at = StateOut(sink), sink, 0.0
    return w


def answer(w, k: int, i: int) -> None:  # noqa: ANN001
    from types import SimpleNamespace

    from protocol import messages as msg

    body = msg.command(k, i, [0.0, 0.0])
    w.on_command(SimpleNamespace(key_expr=Keys("r").command(i),
                                 payload=SimpleNamespace(to_bytes=lambda: body)))  # fmt: skip


def test_a_step_does_not_wait_for_an_agent_that_vanished_while_the_world_sensed_it() -> None:
    """The token went between admit() and the step's expect (while the world sensed): the
    vanish took it out of the step before's expect, and the step waited its whole deadline."""
    w = bare_world("--steps", "4")
    expected: dict[int, set[int]] = {}

    def beacons(k: int, ids: list[int], *_: object) -> None:
        expected[k] = set(w.expect)
        for i in ids:
            if i == 0 or k < 2:  # agent 1 answers steps 0 and 1, then is gone
                answer(w, k, i)

    sense = w.world.sense_step

    def sense_and_vanish():  # noqa: ANN202
        if w.world.k == 2:  # agent 1's confirm timer fires while the world senses step 2
            w._confirm_vanish(1, w.members.token_gen.get(1, 0), w.members.link_epoch)
        return sense()

    w.send_beacons, w.world.sense_step = beacons, sense_and_vanish
    assert w.loop() == "done"
    assert expected[1] == {0, 1} and expected[2] == {0} and expected[3] == {0}
    assert w.stats["missed"] == 0 and w.stats["left"] == [[1, 3]]


def test_realtime_counts_no_departure_as_a_miss_and_keeps_a_bounded_age_histogram() -> None:
    """A departure was a miss in realtime (not in lockstep) and its last command was thrown
    away; the command ages kept one key per distinct age, so an agent that stopped answering
    grew the world's memory by one key a step."""
    from world.process import AGE_MAX

    w = bare_world("--steps", "4", "--realtime", "--ts", "0.001")

    def beacons(k: int, ids: list[int], *_: object) -> None:
        for i in ids:
            answer(w, k, i)
        if k == 2:  # agent 1 answered step 2, then its token went
            w._confirm_vanish(1, w.members.token_gen.get(1, 0), w.members.link_epoch)

    w.send_beacons = beacons
    assert w.loop() == "done"
    assert w.stats["missed"] == 0 and w.stats["left"] == [[1, 3]]
    assert 1 not in w.latest  # gone with the agent: a later agent 1 flies its own commands
    w = bare_world("--realtime")
    w.latest = {0: (0, [0.0, 0.0], 0.0)}  # agent 0 answered step 0 and never again
    for k in range(3 * AGE_MAX):
        w.collect_realtime(k, 0.0, {0})
    assert max(w.ages) == AGE_MAX and len(w.ages) == AGE_MAX + 1


def test_the_world_tells_the_recorder_the_range_a_join_gave(monkeypatch) -> None:  # noqa: ANN001
    """The world senses a joiner with the r of its join; its states now say so (r), where
    the recorder sensed it with the configuration's."""
    from types import SimpleNamespace

    import msgpack

    from world import process as wp

    w = bare_world("--steps", "3", "--deadline", "0.01")  # nobody answers: no wait
    sink = SimpleNamespace(put=lambda _b: None, undeclare=lambda: None)
    monkeypatch.setattr(wp, "publisher", lambda *_a, **_k: sink)
    monkeypatch.setattr(w, "await_routes", lambda _pubs: None)
    w.beacon_kind = "beacon"
    w.admit(0)
    assert w.own_r_list is None
    w.members.join(5, "z", 4.5, 0.0)
    w.members.token_up(5)
    w.members.join(6, "y", None, 0.0)  # the configuration's r: nothing to say
    w.members.token_up(6)
    w.admit(1)
    assert w.own_r_list == [[5, 4.5]]
    sent: list[bytes] = []
    w.states_out.pub = SimpleNamespace(put=sent.append)
    w.loop()
    states = [e for b in sent for e in msgpack.unpackb(b)["entries"]]
    assert states and all(s["r"] == [[5, 4.5]] for s in states)
