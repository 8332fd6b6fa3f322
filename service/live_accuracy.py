"""Live accuracy of one streaming session: each forecast scored when its truth arrives, and intervals
that adapt to this wearer, as pure functions of the session's own data (no clock, no I/O).

A forecast made for the window ending at frame `seq` at output step k (k ms ahead at 1 kHz) is the
knee angle of frame `seq + k`; the session receives that frame k frames later, in the same stream,
so the service can score every forecast itself. Frames skipped by a gap leave their forecasts
unscored.

The intervals start from the manifest's split-conformal half widths (export/intervals.py) and follow
this session by online quantile tracking, the proportional part of conformal PID control
(Angelopoulos, Candes & Tibshirani 2023): after each scored forecast, at each horizon and coverage c,

    q <- max(0, q + eta * (miss - (1 - c))),     miss = 1 if |truth - forecast| > q else 0,

so q grows while misses come more often than 1 - c and shrinks while they come less often; over any
long stretch the share of misses approaches 1 - c whatever the errors do (their Proposition 1, for
errors bounded by some B), and a run of misses cannot make q infinite as ACI's level update can.
The step eta is STEP_SHARE of the manifest's half width at that horizon, so a model with wide intervals
moves them in proportion.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

STEP_SHARE = 0.02  # eta as a share of the calibrated half width: ~50 misses in a row double it


@dataclass
class Scored:
    """The forecasts whose truth arrived in one batch of frames: for each, the frame its window ended
    on, its output columns' absolute errors (deg, one per reported horizon) and, per requested coverage,
    which horizons it missed."""

    seq: list[int]  # Python ints: a protocol seq may exceed int64
    abs_error_deg: np.ndarray  # [n, horizons]
    missed: np.ndarray  # [n, coverages, horizons] bool
    half_width_deg: np.ndarray  # [n, coverages, horizons]: the half widths each was sent with


class LiveAccuracy:
    """One session's knee history, pending forecasts and online half widths.

    `steps`: the output step (1-based) of each reported horizon; `coverages` and `half_widths`
    [coverages, horizons]: the intervals the session asked for, from the manifest (none: scoring only);
    `max_frames`: the most frames one message may carry (the history keeps the last steps[-1] + that)."""

    def __init__(self, steps: list[int], coverages: list[float], half_widths: np.ndarray, max_frames: int):
        self.steps = np.asarray(steps, dtype=np.int64)
        self.half = np.array(half_widths, dtype=np.float64).reshape(len(coverages), len(steps))
        self.eta = STEP_SHARE * self.half
        self.miss_rate = (1.0 - np.asarray(coverages, np.float64))[:, None]  # [c, 1]
        self.knee = np.full(int(self.steps.max()) + max_frames + 1, np.nan)  # ring buffer, frame seq % len
        self.last_seq = -1  # the newest frame written
        self.pending: deque[tuple[int, np.ndarray, np.ndarray]] = deque()  # (seq, forecast [h], half widths sent [c, h])
        self.scored = 0  # since the start: forecasts scored, their summed absolute error [h], their misses [c, h]
        self.error_sum = np.zeros(len(self.steps))
        self.misses = np.zeros(self.half.shape, dtype=np.int64)

    def bounds(self, forecast_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) [coverages, horizons] around a forecast, with the current half widths."""
        return forecast_deg - self.half, forecast_deg + self.half

    def forecast(self, seq: int, forecast_deg: np.ndarray) -> None:
        """Remember a forecast sent for the window ending at `seq`, and the half widths it was sent with."""
        self.pending.append((seq, np.asarray(forecast_deg, np.float64), self.half.copy()))

    def frames(self, first_seq: int, knee_deg: np.ndarray) -> Scored | None:
        """The knee angle of frames first_seq.. arrived: score every forecast whose truth is now all
        here (one whose truth a gap skipped is dropped), update the half widths, return the scores.
        Seqs are the protocol's (up to 2**64): the ring is indexed by seq % its length, in Python ints."""
        n, count = len(self.knee), len(knee_deg)
        if not count:
            return None
        skipped = min(first_seq - self.last_seq - 1, n)  # a gap: the skipped frames have no truth
        if skipped > 0:
            self.knee[(first_seq % n - np.arange(1, skipped + 1)) % n] = np.nan
        kept = min(count, n)
        self.knee[((first_seq + count - kept) % n + np.arange(kept)) % n] = np.asarray(knee_deg, np.float64)[-kept:]
        self.last_seq = max(self.last_seq, first_seq + count - 1)
        seqs, errors, misses, halves = [], [], [], []
        longest, shortest = int(self.steps.max()), int(self.steps.min())  # the horizons come in the client's order
        while self.pending and self.pending[0][0] + longest <= self.last_seq:
            seq, forecast, half = self.pending.popleft()
            if seq + shortest <= self.last_seq - n:  # older than the history: cannot be scored
                continue
            truth = self.knee[(seq % n + self.steps) % n]
            if np.isnan(truth).any():
                continue
            error = np.abs(truth - forecast)
            missed = error[None, :] > half  # [c, h]
            self.half = np.maximum(0.0, self.half + self.eta * (missed - self.miss_rate))
            seqs.append(seq)
            errors.append(error)
            misses.append(missed)
            halves.append(half)
        if not errors:
            return None
        result = Scored(seqs, np.stack(errors), np.stack(misses), np.stack(halves))
        self.scored += len(seqs)
        self.error_sum += result.abs_error_deg.sum(axis=0)
        self.misses += result.missed.sum(axis=0)
        return result
