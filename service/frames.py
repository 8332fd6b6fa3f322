"""The per-frame hot path: decode a frames message into a float32 array, then append it to the session's
preallocated buffer, applying docs/PROTOCOL.md §1.4 (gaps, reordering) and §1.5 (stride).

Everything here is vectorised over frames and channels: one numpy conversion per message, one block
copy into the buffer, one copy per completed window. Per-frame Python work would not hold 8 sessions
at 1 kHz on two cores shared with inference.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from .protocol import BINARY_HEADER, ProtocolError


def check_finite(frames: np.ndarray, seq: int | None, channel_names: list[str], what: str = "frame") -> None:
    if not np.isfinite(frames).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(frames))[0])
        value = float(frames[index])
        kind = "NaN" if np.isnan(value) else ("+Inf" if value > 0 else "-Inf")
        where = ", ".join(f"{name} {i}" for name, i in zip((what, "channel"), index[-2:]))
        channel = channel_names[index[-1]]
        raise ProtocolError("non_finite", f"{where} ({channel}): value is {kind} (or overflows float32)", seq)


def decode_json_frames(data: object, seq: int, n_channels: int, max_frames: int) -> np.ndarray:
    """`frames.data` -> float32 [n, n_channels]; a ProtocolError names the first bad frame."""
    if not isinstance(data, list) or not data:
        raise ProtocolError("invalid_message", "data must be a non-empty list of frames", seq)
    if len(data) > max_frames:
        raise ProtocolError("too_many_frames", f"{len(data)} frames in one message, the limit is {max_frames}", seq)
    try:
        with np.errstate(over="ignore"):  # overflow becomes Inf, refused as non_finite below
            frames = np.asarray(data, dtype=np.float32)
    except (ValueError, TypeError):
        frames = None
    if frames is None or frames.ndim != 2 or frames.shape[1] != n_channels:
        raise diagnose_rows(data, seq, n_channels)
    return frames


def diagnose_rows(data: list, seq: int, n_channels: int) -> ProtocolError:
    """The specific error for frames numpy refused (only on the error path, so a loop is fine)."""
    for i, row in enumerate(data):
        if not isinstance(row, list):
            return ProtocolError("invalid_message", f"frame {i} is not a list of {n_channels} numbers", seq)
        if len(row) != n_channels:
            return ProtocolError("wrong_channel_count", f"frame {i}: expected {n_channels} channel values, got {len(row)}", seq)
        for j, value in enumerate(row):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return ProtocolError("invalid_message", f"frame {i}, channel {j}: {json.dumps(value)[:40]} is not a number", seq)
    return ProtocolError("invalid_message", "data must be a list of frames, each a list of numbers", seq)


def decode_binary_frames(payload: bytes, n_channels: int, max_frames: int) -> tuple[int, np.ndarray]:
    """A binary frames message (docs/PROTOCOL.md §1.3) -> (first_seq, float32 [n, n_channels]) without copying."""
    if len(payload) < BINARY_HEADER.size:
        raise ProtocolError("bad_binary_header", f"binary message of {len(payload)} bytes is shorter than the 12-byte header")
    seq, n = BINARY_HEADER.unpack_from(payload)
    if n == 0:
        raise ProtocolError("bad_binary_header", "n_frames is 0", seq)
    if n > max_frames:
        raise ProtocolError("too_many_frames", f"{n} frames in one message, the limit is {max_frames}", seq)
    expected = BINARY_HEADER.size + 4 * n * n_channels
    if len(payload) != expected:
        raise ProtocolError(
            "wrong_channel_count",
            f"binary message is {len(payload)} bytes; {n} frames x {n_channels} channels need {expected} (12 + 4*n*N)",
            seq,
        )
    return seq, np.frombuffer(payload, dtype="<f4", offset=BINARY_HEADER.size).reshape(n, n_channels)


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

    def __init__(self, seq_len: int, n_channels: int, stride: int, max_frames: int, max_gap: int, order: np.ndarray | None = None):
        self.seq_len, self.stride, self.max_gap = seq_len, stride, max_gap
        self.order = order  # model column j <- client column order[j]; None when the client uses model order
        self.data = np.zeros((2 * (seq_len + max_frames + max_gap), n_channels), dtype=np.float32)
        self.reset()

    def reset(self) -> None:
        self.end = 0  # write position in `data`
        self.count = 0  # frames since the start or the last reset
        self.expected: int | None = None  # seq of the next frame

    def _room(self, n: int) -> None:
        if self.end + n > len(self.data):
            keep = min(self.count, self.seq_len)
            self.data[:keep] = self.data[self.end - keep : self.end]
            self.end = keep

    def _write(self, frames: np.ndarray) -> None:
        n = len(frames)
        self._room(n)
        out = self.data[self.end : self.end + n]
        if self.order is None:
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
