"""Admission of new connections (service.admission): a token bucket per client address, and first
requests parsed one per turn of the event loop."""

from __future__ import annotations

import asyncio

from kneecast.service.admission import ConnectionRate, OnePerTurn


def test_a_burst_is_admitted_then_the_rate_applies():
    budget = ConnectionRate(rate_per_s=10, burst=5)
    assert [budget.allow("10.0.0.1", 0.0) for _ in range(7)] == [True] * 5 + [False] * 2
    assert not budget.allow("10.0.0.1", 0.05)  # half a token back
    assert budget.allow("10.0.0.1", 0.1)  # one token back: one connection
    assert not budget.allow("10.0.0.1", 0.1)
    assert [budget.allow("10.0.0.1", 10.0) for _ in range(6)] == [True] * 5 + [False]  # refilled to the burst, no more


def test_addresses_have_their_own_buckets():
    budget = ConnectionRate(rate_per_s=1, burst=2)
    assert [budget.allow("10.0.0.1", 0.0) for _ in range(3)] == [True, True, False]
    assert [budget.allow("10.0.0.2", 0.0) for _ in range(3)] == [True, True, False]


def test_refused_attempts_do_not_spend_tokens():
    """A client hammering while refused gets its next connection as soon as a token is back."""
    budget = ConnectionRate(rate_per_s=2, burst=1)
    assert budget.allow("a", 0.0)
    assert not any(budget.allow("a", t / 100) for t in range(1, 50))  # 49 refused attempts in 0.5 s
    assert budget.allow("a", 0.5)


def test_retry_after_is_the_whole_seconds_until_a_token():
    budget = ConnectionRate(rate_per_s=0.25, burst=1)
    budget.allow("a", 0.0)
    assert budget.retry_after_s("a") == 4
    assert ConnectionRate(rate_per_s=100, burst=1).retry_after_s("new") == 1  # never 0: at least a second


def test_memory_is_bounded_by_forgetting_the_least_recently_seen():
    budget = ConnectionRate(rate_per_s=1, burst=1, max_addresses=3)
    for address in ("a", "b", "c"):
        budget.allow(address, 0.0)
    budget.allow("a", 0.0)  # refused, and now the most recently seen
    budget.allow("d", 0.0)  # evicts b
    assert list(budget.buckets) == ["c", "a", "d"]
    assert budget.allow("b", 0.0)  # forgotten: a full bucket again, like an address quiet long enough


def test_first_requests_are_parsed_one_per_turn_in_order():
    """A burst arriving in one turn: the first is parsed at once, each of the others on a turn of its
    own, in arrival order; one that closed while it waited gives its turn to the next."""

    class Arrival:  # a new connection, as OnePerTurn sees one
        def __init__(self, name: str, closed: bool = False):
            self.name, self.closed = name, closed

        def resume(self) -> None:
            resumed.append(self.name)

    async def turns() -> list[list[str]]:
        pace = OnePerTurn()
        arrivals = [Arrival("a"), Arrival("b"), Arrival("c", closed=True), Arrival("d")]
        assert [pace.take(arrival) for arrival in arrivals] == [True, False, False, False]
        seen = []
        for _ in range(3):
            await asyncio.sleep(0)  # one turn of the event loop
            seen.append(list(resumed))
        assert pace.take(Arrival("e"))  # nobody waiting, the turn free: at once
        return seen

    resumed: list[str] = []
    assert asyncio.run(turns()) == [["b"], ["b", "d"], ["b", "d"]]
