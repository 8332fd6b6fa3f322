"""A read-only observer of a streaming session: the session's messages, mirrored, never waited for.

The session hands every message to each observer's outbox, a bounded deque that drops its oldest
entry when full (O(1), no await); the observer's own task writes the outbox to its socket. A slow
observer loses messages (counted in kneecast_observer_messages_dropped_total); it cannot slow the session.
"""

from __future__ import annotations

import asyncio
from collections import deque

from fastapi import WebSocket

OUTBOX = 512  # ~1.5 s of a 1 kHz session's mirrored messages at 4 ms per frames message plus 100 Hz forecasts


class Observer:
    def __init__(self, ws: WebSocket, dropped_counter):
        self.ws, self.dropped_counter = ws, dropped_counter
        self.outbox: deque[str | bytes] = deque(maxlen=OUTBOX)
        self.wake = asyncio.Event()
        self.ended = False

    def offer(self, message: str | bytes) -> None:
        """Called by the session for every message: never blocks, never raises."""
        if len(self.outbox) == OUTBOX:
            self.dropped_counter.inc()
        self.outbox.append(message)
        self.wake.set()

    def end(self) -> None:
        """The observed session is gone: send what is left, then stop."""
        self.ended = True
        self.wake.set()

    async def pump(self) -> None:
        """Write the outbox to the socket until the session ends (returns) or the observer leaves (raises)."""
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.outbox:
                message = self.outbox.popleft()
                if isinstance(message, bytes):
                    await self.ws.send_bytes(message)
                else:
                    await self.ws.send_text(message)
            if self.ended:
                return
