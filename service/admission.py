"""Admission of new connections: per client address, a token bucket each, checked when a TCP connection
is accepted and before any HTTP parsing; then, for all of them, their first requests parsed one per
turn of the event loop (service.uvicorn_server).

Why: a WebSocket handshake and session start cost the event loop about 2 ms of CPU, so one client that
opens connections in a loop (a reconnect bug, a flood) takes a core from everybody's forecasts. A
refused connection costs a 429 written to a fresh socket. Sessions already open are never touched.
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict, deque


class ConnectionRate:
    """`rate_per_s` new connections per second per address, in bursts of up to `burst`.

    At most `max_addresses` buckets are kept, the least recently seen dropped first: a dropped address
    starts again with a full bucket, exactly as one that was quiet long enough to refill."""

    def __init__(self, rate_per_s: float, burst: int, max_addresses: int = 4096):
        self.rate_per_s, self.burst, self.max_addresses = rate_per_s, burst, max_addresses
        self.buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # address -> (tokens, when)

    def allow(self, address: str, now: float) -> bool:
        """Take a token for one new connection from `address` at time `now` (seconds); False: refuse it."""
        tokens, when = self.buckets.pop(address, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - when) * self.rate_per_s)
        allowed = tokens >= 1.0
        self.buckets[address] = (tokens - 1.0 if allowed else tokens, now)
        if len(self.buckets) > self.max_addresses:
            self.buckets.popitem(last=False)
        return allowed

    def retry_after_s(self, address: str) -> int:
        """Whole seconds until `address` has a token again (the 429's Retry-After)."""
        tokens, _ = self.buckets.get(address, (float(self.burst), 0.0))
        return max(1, int(-(-(1.0 - tokens) // self.rate_per_s)))


class OnePerTurn:
    """New connections' first requests are parsed one per turn of the event loop; the others wait,
    reading paused, for a later turn, in the order they came.

    Why: an admitted WebSocket handshake and session start cost the event loop 0.7-1.5 ms, and a burst
    the budget lets through (`burst` at once: a lab starting together, or a flood) ran back to back,
    holding every open session's frames for 30-90 ms. One per turn, the open sessions' messages are
    read and answered between them. Waiting costs a connection about one turn per connection ahead
    of it."""

    def __init__(self):
        self.taken = False  # a first request was parsed in this turn
        self.waiting: deque = deque()  # connections with a first request read but not parsed: .closed, .resume()

    def take(self, connection) -> bool:
        """True: parse now. False: `connection.resume()` is called on a later turn, unless it has closed by then."""
        if self.taken:
            self.waiting.append(connection)
            return False
        self.take_turn()
        return True

    def take_turn(self) -> None:
        self.taken = True
        asyncio.get_running_loop().call_soon(self.next_turn)

    def next_turn(self) -> None:
        self.taken = False
        while self.waiting:
            connection = self.waiting.popleft()
            if not connection.closed:
                self.take_turn()
                connection.resume()
                return
