"""A read-only observer of a streaming session: the session's messages, mirrored, never waited for.

The session hands every message to each observer's outbox, a bounded deque that drops its oldest
entry when full (O(1), no await, no encoding); the observer's own task writes the outbox to its
socket every FLUSH_S, as at most one binary message per contiguous run of frames and one text message
of JSON lines, so an observer costs the server a few writes a second whatever its session's rate. A
slow observer loses messages (kneecast_observer_messages_dropped_total); it cannot slow the session.
"""

from __future__ import annotations

import asyncio
from collections import deque

import numpy as np
from fastapi import WebSocket

from kneecast.protocol import encode_binary_frames

OUTBOX = 512  # messages kept per observer: seconds of a 1 kHz session's frames messages and forecasts
FLUSH_S = 0.05  # an observer sees its session at most this much later; the session's own client is not delayed

Mirrored = str | tuple[int, np.ndarray]  # a text message the session sent, or (first seq, frames) it accepted


def frame_runs(frames: list[tuple[int, np.ndarray]]) -> list[tuple[int, np.ndarray]]:
    """Consecutive frames messages merged: [(first seq, frames [n, N])], one per contiguous run of seq."""
    runs: list[tuple[int, list[np.ndarray], int]] = []  # (first seq, parts, next seq)
    for seq, block in frames:
        if runs and runs[-1][2] == seq:
            first, parts, _ = runs[-1]
            runs[-1] = (first, [*parts, block], seq + len(block))
        else:
            runs.append((seq, [block], seq + len(block)))
    return [(first, np.concatenate(parts)) for first, parts, _ in runs]


class Observer:
    def __init__(self, ws: WebSocket, dropped_counter):
        self.ws, self.dropped_counter = ws, dropped_counter
        self.outbox: deque[Mirrored] = deque(maxlen=OUTBOX)
        self.wake = asyncio.Event()
        self.ended = False

    def offer(self, message: Mirrored) -> None:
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
        """Flush the outbox until the session ends (returns) or the observer leaves (raises)."""
        while True:
            await self.wake.wait()
            await asyncio.sleep(FLUSH_S)
            self.wake.clear()
            batch = [self.outbox.popleft() for _ in range(len(self.outbox))]
            for seq, frames in frame_runs([m for m in batch if not isinstance(m, str)]):
                await self.ws.send_bytes(encode_binary_frames(seq, frames))
            texts = [m for m in batch if isinstance(m, str)]
            if texts:
                await self.ws.send_text("\n".join(texts))
            if self.ended and not self.outbox:
                return
