"""Who is in the run: joins, presence tokens, departures and misses, as one pure state machine.

The world process feeds it what Zenoh tells it (join queries, liveliness PUTs and DELETEs) and
asks it, between steps, which agents to admit and which to remove (``docs/protocol.md``,
sections 5, 6, 7 and 12).  No I/O, no clock of its own (times are passed in), no lock (the
caller holds one): every rule is unit-tested without processes (``tests/test_membership.py``).

An id is *claimed* by the join that got it (by its nonce), *present* while its liveliness token
is up, and *ready* when both; the world admits ready ids at the start of a step.  A claimed id
whose token never shows is freed after ``join_grace`` seconds.  When a token vanishes because
the router went (not the agent), the id is *suspended* until the router is back.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from protocol.messages import MAX_AGENTS  # ids are 0 <= id < MAX_AGENTS

MAX_PENDING = 1000  # joins waiting for their token at once; more are refused (a join flood)
JOIN_GRACE = 10.0  # s: a join whose presence token never appears frees its id after this


@dataclass
class JoinAnswer:
    """The world's answer to one join: admitted with ``id``, or refused with ``reason``."""

    ok: bool
    id: int | None
    reason: str = ""
    new: bool = False  # the id was claimed by this join (not a retry of an earlier one)


@dataclass
class Membership:
    """Joins, tokens and misses of one run (see the module docstring)."""

    max_misses: int = 5
    join_grace: float = JOIN_GRACE
    max_pending: int = MAX_PENDING
    max_agents: int = MAX_AGENTS
    claimed: dict[int, str] = field(default_factory=dict)  # id -> nonce of its join
    claimed_at: dict[int, float] = field(default_factory=dict)
    r_of: dict[int, float] = field(default_factory=dict)  # sensing range a join gave
    present: set[int] = field(default_factory=set)  # ids whose token is up
    pending: set[int] = field(default_factory=set)  # claimed, token not seen yet
    suspended: set[int] = field(default_factory=set)  # token lost with the router
    dropped: set[int] = field(default_factory=set)  # dropped for misses: may not join again
    to_remove: set[int] = field(default_factory=set)  # gone: remove at the next step
    token_gen: dict[int, int] = field(default_factory=dict)  # +1 on every PUT of a token
    misses: dict[int, int] = field(default_factory=dict)  # missed steps in a row
    link_epoch: int = 0  # +1 whenever the router is seen gone
    ended: bool = False  # the run is over: every join is refused

    # -- joins ----------------------------------------------------------------------------
    def join(self, want: int | None, nonce: str, r: float | None, now: float) -> JoinAnswer:
        """A join query: ``want`` an id or None (the lowest free one), ``nonce`` the asking
        process's (a retry with the same nonce gets the same id), ``r`` its sensing range."""
        if self.ended:
            return JoinAnswer(False, want, "the run is over")
        if want is not None and want in self.claimed and self.claimed[want] != nonce:
            return JoinAnswer(False, want, f"id {want} is already taken by a live agent")
        i = want
        if i is None:  # an auto join's retry gets its id again, unless that was dropped
            i = next((c for c, n in self.claimed.items() if n == nonce), None)
        if i is not None and i in self.dropped:
            return JoinAnswer(False, i, f"id {i} was dropped from this run")
        if i is None:
            i = 0
            while i in self.claimed or i in self.dropped:
                i += 1
        if i in self.claimed:
            return JoinAnswer(True, i)  # a retry: the same answer again
        if i >= self.max_agents:
            return JoinAnswer(False, want, "no free id")
        if len(self.pending) >= self.max_pending:
            return JoinAnswer(False, want, "too many joins waiting for their token")
        self.claimed[i] = nonce
        self.claimed_at[i] = now
        if i not in self.present:
            self.pending.add(i)
        self.r_of.pop(i, None)
        if r is not None:
            self.r_of[i] = float(r)
        return JoinAnswer(True, i, new=True)

    def expire(self, now: float) -> list[int]:
        """Free the claims whose token has not shown within ``join_grace``; returns them."""
        out = [
            i for i in sorted(self.pending) if now - self.claimed_at.get(i, now) > self.join_grace
        ]
        for i in out:
            self.claimed.pop(i, None)
            self.pending.discard(i)
        return out

    def ready(self) -> set[int]:
        """Ids that joined and whose presence token is up."""
        return self.claimed.keys() & self.present

    # -- presence tokens ------------------------------------------------------------------
    def token_up(self, i: int) -> None:
        self.token_gen[i] = self.token_gen.get(i, 0) + 1
        self.present.add(i)
        self.pending.discard(i)
        self.suspended.discard(i)

    def suspend(self, i: int) -> bool:
        """Agent i's token went with the router; True if it is the first such (log it)."""
        first = not self.suspended
        self.suspended.add(i)
        self.link_epoch += 1
        return first

    def still_gone(self, i: int, gen: int) -> bool:
        """A token DELETE seen at generation ``gen`` still stands (no PUT since, and not
        already taken for the router's)."""
        return self.token_gen.get(i, 0) == gen and i not in self.suspended

    def vanish(self, i: int, in_flock: bool) -> bool:
        """Agent i's token is gone for good: free its id; True when it must leave the flock
        (``in_flock``: the world holds it or waits for its command)."""
        self.present.discard(i)
        self.pending.discard(i)
        self.claimed.pop(i, None)
        self.r_of.pop(i, None)
        if in_flock:
            self.to_remove.add(i)
        return in_flock

    def resume(self) -> list[int]:
        """The router is back: the suspended agents whose token did not return are gone."""
        out = sorted(self.suspended)
        self.suspended.clear()
        return out

    # -- between steps --------------------------------------------------------------------
    def changes(self, live: set[int]) -> tuple[list[int], list[int]]:
        """(leaving, entering) at the start of a step, ``live`` the ids in the world now."""
        gone = set(self.to_remove)
        self.to_remove.clear()
        new = sorted(self.ready() - live - gone - self.dropped)
        for i in new:
            self.misses[i] = 0
        return sorted(gone), new

    def answered(self, i: int) -> None:
        """Agent i's command came in time: its misses in a row start again."""
        self.misses[i] = 0

    def missed(self, i: int) -> bool:
        """Agent i missed a step; True when that makes ``max_misses`` in a row (drop it)."""
        self.misses[i] = self.misses.get(i, 0) + 1
        return self.misses[i] >= self.max_misses

    def drop(self, i: int) -> None:
        """Drop agent i for its misses: it leaves at the next step and may not join again."""
        self.dropped.add(i)
        self.to_remove.add(i)
