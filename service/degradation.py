"""When a session's forecast is no longer what its model's card promises, for one of two reasons.

`flat`: an input channel reads a flat line. A disconnected EMG electrode, an unplugged goniometer or a
sub-stream that stopped arriving reads a constant; a connected sensor on a moving person never
repeats one value for half a second (the 100 Hz knee held on a 1 kHz clock repeats for 10 frames).

`error`: the session's own forecasts, scored as their truth arrives (service.live_accuracy), have
been far worse than the validation people's for a second: a wearer unlike them, a unit mix-up, a
sensor placed elsewhere. The measure is the last second's mean absolute error summed over the
reported horizons, over the validation people's 90 % errors (the manifest's half widths) summed the
same way. On the real-data model's validation people it stays below 1 (training/interval_shift.py
reports its highest value per stream), so ERROR_RATIO is twice that, and it recovers below 1.

Either way the session is told once when it starts (`forecast_degraded`) and once when it ends
(`forecast_recovered`), and forecasts go on. Pure functions of what the session accepted and scored:
numpy only, no clock.
"""

from __future__ import annotations

import numpy as np

FLAT_S = 0.5  # a channel repeating one value this long is flat (within the 1 s a controller is told by)
ERROR_S = 1.0  # the running error is the mean over the forecasts of the last second
ERROR_RATIO = 2.0  # degraded above twice the validation people's 90 % error (their running ratio stays below 1)
RECOVER_RATIO = 1.0  # recovered below the validation people's 90 % error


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


class RunningError:
    """The ratio of the last `window` scored forecasts' error to the validation people's 90 % error,
    and whether it is flagged. `reference_deg`: the manifest's 90 % half widths at the reported horizons."""

    def __init__(self, reference_deg: np.ndarray, window: int):
        self.scale = 1.0 / max(float(np.sum(reference_deg)), 1e-9)
        self.recent = np.zeros(window)  # ring of per-forecast ratios
        self.count = 0
        self.flagged = False

    @property
    def ratio(self) -> float | None:
        """The running ratio, once a window of forecasts has been scored."""
        return float(self.recent.mean()) if self.count >= len(self.recent) else None

    def scored(self, abs_error_deg: np.ndarray) -> str | None:
        """Forecasts [n, horizons] just scored -> "forecast_degraded", "forecast_recovered" or None."""
        ratios = np.asarray(abs_error_deg, np.float64).sum(axis=1) * self.scale
        n = len(self.recent)
        for value in ratios[-n:]:
            self.recent[self.count % n] = value
            self.count += 1
        ratio = self.ratio
        if ratio is None:
            return None
        if not self.flagged and ratio > ERROR_RATIO:
            self.flagged = True
            return "forecast_degraded"
        if self.flagged and ratio < RECOVER_RATIO:
            self.flagged = False
            return "forecast_recovered"
        return None
