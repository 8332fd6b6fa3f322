"""The per-frame hot path after decoding (service.tensors): append a message's frames to the session's
preallocated buffer, applying docs/PROTOCOL.md §1.4 (gaps, reordering) and §1.5 (stride).

Everything here is vectorised over frames and channels: one block copy into the buffer, one copy per
completed window. Per-frame Python work would not hold 8 sessions
at 1 kHz on two cores shared with inference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Appended:
    """What one append did: the sequence event (if any), the newest completed window (a copy), counts."""

    gap: tuple[str, int, int] | None  # (action, expected_seq, frames) per PROTOCOL §1.4
    last_seq: int  # seq of the last frame in the buffer
    frames_needed: int  # frames still missing before the first window (0 once warm)
    windows: int  # windows completed by this append
    window: np.ndarray | None  # the newest of them, [seq_len, n_channels], owned by the caller
    window_seq: int | None  # seq of that window's last frame


class FrameBuffer:
    """A session's preallocated frame history with sequence tracking.

    Storage is linear with headroom: frames are block-copied at `end`; when the next block would not
    fit, the last seq_len frames move to the front (one memmove every ~capacity frames), so any window
    is a contiguous slice.
    """

    def __init__(self, seq_len: int, n_channels: int, stride: int, max_frames: int, max_gap: int,
                 order: np.ndarray | None = None, transform=None):
        self.seq_len, self.stride, self.max_gap = seq_len, stride, max_gap
        self.order = order  # model column j <- client column order[j]; None when the client uses model order
        self.transform = transform  # the model's preprocessing (gait.transforms.StreamTransform), stateful, or None
        self.data = np.zeros((2 * (seq_len + max_frames + max_gap), n_channels), dtype=np.float32)
        self.reset()

    def reset(self) -> None:
        self.end = 0  # write position in `data`
        self.count = 0  # frames since the start or the last reset
        self.expected: int | None = None  # seq of the next frame
        if self.transform is not None:  # a reset starts a new stream: the filters forget the old one
            self.transform.reset()

    def _room(self, n: int) -> None:
        if self.end + n > len(self.data):
            keep = min(self.count, self.seq_len)
            self.data[:keep] = self.data[self.end - keep : self.end]
            self.end = keep

    def _write(self, frames: np.ndarray) -> None:
        n = len(frames)
        self._room(n)
        out = self.data[self.end : self.end + n]
        if self.transform is not None:  # exactly the frames the buffer keeps, in model order, pass the filters
            out[...] = self.transform.apply(frames if self.order is None else frames[:, self.order])
        elif self.order is None:
            out[...] = frames
        else:
            np.take(frames, self.order, axis=1, out=out)
        self.end += n
        self.count += n

    def _hold(self, n: int) -> None:
        self._room(n)
        self.data[self.end : self.end + n] = self.data[self.end - 1]
        self.end += n
        self.count += n

    def _boundaries(self, count: int) -> int:
        """How many windows have completed after `count` frames."""
        return 0 if count < self.seq_len else (count - self.seq_len) // self.stride + 1

    def append(self, seq: int, frames: np.ndarray) -> Appended:
        gap = None
        if self.expected is not None and seq != self.expected:
            expected = self.expected
            if seq > expected:
                missing = seq - expected
                if missing <= self.max_gap:
                    self._hold(missing)
                    gap = ("held", expected, missing)
                else:
                    self.reset()
                    gap = ("reset", expected, missing)
            else:
                late = min(len(frames), expected - seq)
                frames, seq = frames[late:], seq + late
                gap = ("dropped", expected, late)
        before = self.count
        if len(frames):
            self._write(frames)
            self.expected = seq + len(frames)
        last_seq = self.expected - 1
        windows = self._boundaries(self.count) - self._boundaries(before)
        window = window_seq = None
        if windows:
            offset = (self.count - self.seq_len) % self.stride  # frames written after the newest boundary
            stop = self.end - offset
            window = self.data[stop - self.seq_len : stop].copy()
            window_seq = last_seq - offset
        return Appended(gap, last_seq, max(0, self.seq_len - self.count), windows, window, window_seq)
