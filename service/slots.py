"""A streaming session's slot in its model's engine: the real-time policy of docs/PROTOCOL.md §1.6.

The slot decides, for each completed window, whether it replaces the window still waiting for a
batch (freshest window wins), is dropped (two forecasts already in flight, or the client reads more
than `max_client_lag_s` behind what was sent: its forecast would be stale on arrival, and computing
it would take the core from sessions that read), or is submitted (on probation, yielding to the
established sessions' windows in the batcher, for the session's first `probation_s`); and, for
each computed forecast, whether it may still be sent (never out of seq order). Every window that is
not sent is counted stale, once. The WebSocket side (service.stream) only sends what the slot allows.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from .engine import InferenceEngine, WindowContext, WorkItem

MAX_IN_FLIGHT = 2  # one computing, one computed but not yet written: the client reads slower than we forecast
CLIENT_LAG_EXTENSION = "kneecast.client_lag_s"  # the ASGI scope extension service.uvicorn_server provides


def never_lagging() -> float:
    return 0.0


class StreamSlot:
    def __init__(self, engine: InferenceEngine, client_lag_s: Callable[[], float] = never_lagging, max_client_lag_s: float = 1.0,
                 probation_s: float = 0.0):  # fmt: skip
        self.engine = engine
        self.client_lag_s, self.max_client_lag_s = client_lag_s, max_client_lag_s
        self.probation_until = time.perf_counter() + probation_s  # WindowContext.received's clock
        self.waiting: WorkItem | None = None  # the newest submitted item, replaceable until a worker takes it
        self.in_flight: list[WorkItem] = []  # submitted and not yet released, oldest first
        self.last_sent_seq = -1
        self.stale = 0  # windows not forecast since the last prediction sent

    def offer(self, window: np.ndarray, context: WindowContext, superseded: int = 0) -> WorkItem | None:
        """A completed window [1, seq_len, N] (and `superseded` older ones completed by the same message,
        never forecast). Returns the new item to deliver, or None when the window took the waiting
        item's place or was dropped."""
        self.count_stale(superseded)
        if self.client_lag_s() > self.max_client_lag_s:
            self.count_stale(1)
            return None
        if self.waiting is not None and self.engine.replace(self.waiting, window, context):
            self.count_stale(1)
            return None
        if len(self.in_flight) >= MAX_IN_FLIGHT:
            self.count_stale(1)
            return None
        self.waiting = self.engine.submit(window, context, probation=context.received < self.probation_until)
        self.in_flight.append(self.waiting)
        return self.waiting

    def in_order(self, item: WorkItem) -> bool:
        """For a computed item: True if it may be sent; False if a newer window's forecast went out first
        (several workers), which makes it stale like a replaced window."""
        if item.context.seq < self.last_sent_seq:
            self.count_stale(1)
            return False
        self.last_sent_seq = item.context.seq
        return True

    def take_stale(self) -> int:
        """The stale count for the prediction being sent (PROTOCOL `stale_replaced`), reset to 0."""
        stale, self.stale = self.stale, 0
        return stale

    def release(self, item: WorkItem) -> None:
        """The item's forecast was written (or failed, or its session went away): it is no longer in flight."""
        self.in_flight.remove(item)
        if self.waiting is item:
            self.waiting = None

    def close(self) -> None:
        """The session is gone: what no worker has taken yet is never computed."""
        for item in self.in_flight:
            self.engine.cancel(item)

    def count_stale(self, n: int) -> None:
        if n:
            self.stale += n
            self.engine.metrics.stale.inc(n)
