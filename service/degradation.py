"""Which of a session's input channels read a flat line: a loose electrode or a stalled sensor.

A disconnected EMG electrode, an unplugged goniometer or a sub-stream that stopped arriving reads a
constant; a connected sensor on a moving person never repeats one value for half a second (the 100 Hz
knee held on a 1 kHz clock repeats for 10 frames). The model has never seen such a channel, so its
forecast is no longer what its card promises: the session is told once when a channel goes flat
(`forecast_degraded`) and once when it varies again (`forecast_recovered`), and forecasts go on.
A pure function of the frames the session accepted: numpy only, no clock.
"""

from __future__ import annotations

import numpy as np

FLAT_S = 0.5  # a channel repeating one value this long is flat (within the 1 s a controller is told by)


class FlatChannels:
    """Per channel: how many frames in a row ended on the same value, and whether it is flagged."""

    def __init__(self, n_channels: int, flat_frames: int):
        self.flat_frames = flat_frames
        self.last = np.full(n_channels, np.nan)
        self.run = np.zeros(n_channels, dtype=np.int64)  # frames in a row equal to `last`
        self.flagged = np.zeros(n_channels, dtype=bool)

    def frames(self, frames: np.ndarray) -> tuple[list[int], list[int]]:
        """Frames [T, C] accepted in arrival order -> (channels that just went flat, channels that just
        varied again)."""
        if not len(frames):
            return [], []
        values = np.asarray(frames, np.float64)
        changed = values[1:] != values[:-1]  # [T-1, C]
        within = changed.any(axis=0)
        # the trailing run of each channel in this message: the frames from its last change on (all, if none)
        run_start = len(values) - 1 - np.argmax(changed[::-1], axis=0) if len(changed) else np.zeros(len(self.run), np.int64)
        tail = len(values) - np.where(within, run_start, 0)
        continues = ~within & (values[0] == self.last)
        varied = within | (values[0] != self.last)
        self.run = np.where(continues, self.run + len(values), tail)
        self.last = values[-1]
        went_flat = ~self.flagged & (self.run >= self.flat_frames)
        recovered = self.flagged & varied
        self.flagged = (self.flagged & ~varied) | went_flat
        return np.flatnonzero(went_flat).tolist(), np.flatnonzero(recovered).tolist()
