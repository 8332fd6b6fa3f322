"""Online alignment of sensor streams with their own rates onto one model clock (docs/lsl.md "Alignment").

Each stream delivers timestamped samples (seconds on one shared clock: LSL time after
`time_correction` in the bridge, seq / rate_hz inside the service). The output is one frame per
tick of the model's clock: tick k is at time k / rate_hz, so a frame's seq is its tick and its time
is seq / rate_hz. Each stream fills its own columns of a frame: each channel at a tick is its stream's newest sample at or before the tick (sample-and-hold). That
is the causal rule every part of kneecast follows: no value of a frame depends on a sample later than
the frame, online or offline (`sample_and_hold` is the one implementation the recording loaders use
too). Interpolating a slow stream linearly would pull each frame toward the *next* sample: up to one
period of the future, which a live stream does not have.

Release, with no lookahead: a stream covers the ticks before its newest sample's time plus one period
(its next sample is not due before then), so a tick is emitted as soon as every stream covers it; an
on-time stream never delays a frame. A stream that is late is waited for at most `max_wait_s` past the
newest data of any stream (default: the slowest stream's period), then held at its newest value: that
wait costs latency, never causality.

Dropouts, late and out-of-order data (each reported as an `AlignmentEvent`):
- a stream that falls silent is held; when it resumes, one `held` event gives the ticks held;
- a stream silent for longer than `max_hold_s` ends the run: a `reset` event, no frames until it
  is back, then frames resume at its first new sample (the seq jumps, so a consumer restarts its window);
- samples older than the newest emitted tick are dropped (frames already out are never rewritten):
  a `dropped` event counts them; out-of-order samples still ahead of it are sorted in.
Drift is no special case: timestamps, not sample counts, place every sample, so a clock that runs
100 ppm fast only moves its samples, and no tick waits or is skipped because of it.

Pure numpy, no I/O: the bridge (kneecast.lsl) and the service (service/alignment.py) both use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

TICK_EPS = 1e-9  # ticks within this many ticks of a sample time count as at it (float rounding of k / rate)
SAME_INSTANT_S = 1e-12  # a sample this close to a tick is at it (k / rate and a sample's time round differently)
SAME_INSTANT_ULPS = 4  # ... or this many float64 steps of the time: 1e-12 s is below one step past ~4500 s of a clock
DUE_EPS = 1e-6  # ticks this close below a stream's next due sample count as at it (rounding of newest + period)


@dataclass(frozen=True)
class StreamSpec:
    name: str
    rate_hz: float  # nominal rate: when its next sample is due, and the default wait for a late stream
    n_channels: int

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class AlignmentEvent:
    stream: str
    action: Literal["held", "reset", "dropped"]
    seq: int  # held/reset: the first held tick; dropped: the newest tick already emitted
    frames: int  # held/reset: ticks held; dropped: samples dropped


@dataclass
class Aligned:
    first_seq: int | None  # tick of frames[0]; None when no frame was emitted
    frames: np.ndarray  # [n, total channels] float32, streams' columns in the order of the specs
    events: list[AlignmentEvent] = field(default_factory=list)


def sample_and_hold(ticks_s: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values [n, ...] of one stream at `ticks_s`: at each tick the newest sample at or before it.

    A tick before the stream's first sample has no causal value: ValueError (callers start their clock
    at the latest first sample of all streams)."""
    ticks_s, times = np.asarray(ticks_s, np.float64), np.asarray(times, np.float64)
    same_instant = np.maximum(SAME_INSTANT_S, SAME_INSTANT_ULPS * np.spacing(np.abs(ticks_s)))
    newest = times.searchsorted(ticks_s + same_instant, side="right") - 1
    if len(newest) and newest[0] < 0:
        raise ValueError(f"tick at {ticks_s[0]:.6f} s precedes the stream's first sample at {times[0]:.6f} s")
    return np.asarray(values)[newest]


def align_offline(streams: list[tuple[np.ndarray, np.ndarray]], specs: list[StreamSpec], rate_hz: float,
                  first_seq: int, n: int) -> np.ndarray:
    """The offline reference: every stream's whole recording held onto ticks first_seq.. (float32)."""
    ticks_s = np.arange(first_seq, first_seq + n) / rate_hz
    columns = [sample_and_hold(ticks_s, t, np.asarray(v, float).reshape(len(t), -1)) for t, v in streams]
    return np.concatenate(columns, axis=1).astype(np.float32)


class _Buffer:
    """One stream's samples not yet behind the emitted ticks, in time order."""

    def __init__(self, n_channels: int):
        self.times = np.empty(0)
        self.values = np.empty((0, n_channels))
        self.hold_start: int | None = None  # first tick of the current hold run

    @property
    def newest(self) -> float:
        return float(self.times[-1])


class Aligner:
    """Aligns streams onto ticks k / rate_hz; `push` samples, then `advance` to take the frames that are ready."""

    def __init__(self, specs: list[StreamSpec], rate_hz: float, max_wait_s: float | None = None, max_hold_s: float = 1.0):
        if not specs:
            raise ValueError("an aligner needs at least one stream")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"stream names must be unique, got {names}")
        self.specs, self.rate_hz = list(specs), float(rate_hz)
        self.max_wait_s = max(s.period_s for s in specs) if max_wait_s is None else float(max_wait_s)
        self.max_hold_ticks = max(1, int(round(max_hold_s * self.rate_hz)))
        self.buffers = [_Buffer(s.n_channels) for s in specs]
        self.next_tick: int | None = None  # None before the start and after a reset
        self.emitted_until = -math.inf  # time of the newest emitted tick
        self.last_emitted = -(1 << 62)  # the newest emitted tick

    @property
    def n_channels(self) -> int:
        return sum(s.n_channels for s in self.specs)

    def push(self, stream: int, times, values) -> list[AlignmentEvent]:
        """Add samples (times [n] seconds, values [n, c]) of stream `stream`; returns a `dropped` event
        when some were older than the newest emitted tick."""
        spec, buffer = self.specs[stream], self.buffers[stream]
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        values = np.asarray(values, dtype=np.float64).reshape(len(times), -1 if len(times) else spec.n_channels)
        if values.shape[1] != spec.n_channels:
            raise ValueError(f"stream {spec.name!r}: {values.shape[1]} channels per sample, expected {spec.n_channels}")
        if not len(times):
            return []
        events = []
        if times.min() < self.emitted_until:
            late = times < self.emitted_until
            events.append(AlignmentEvent(spec.name, "dropped", (self.next_tick or 0) - 1, int(late.sum())))
            times, values = times[~late], values[~late]
        if len(times):
            in_order = (not len(buffer.times) or times[0] >= buffer.times[-1]) and not (times[1:] < times[:-1]).any()
            times, values = np.concatenate([buffer.times, times]), np.concatenate([buffer.values, values])
            if not in_order:  # sort it in (stable, so equal times keep arrival order)
                order = np.argsort(times, kind="stable")
                times, values = times[order], values[order]
            buffer.times, buffer.values = times, values
        return events

    def advance(self, now: float | None = None) -> Aligned:
        """The frames every stream is ready for (see the module docstring); `now` defaults to the newest
        sample time of any stream, which keeps the result a function of the data alone."""
        empty = Aligned(None, np.empty((0, self.n_channels), np.float32))
        if any(len(b.times) == 0 for b in self.buffers):
            return empty
        if now is None:
            now = max(b.newest for b in self.buffers)
        if self.next_tick is None:  # the start, or a restart after a reset: never a tick already emitted
            start = max(float(b.times[0]) for b in self.buffers)
            self.next_tick = max(math.ceil(start * self.rate_hz - TICK_EPS), self.last_emitted + 1)
        waited = math.floor((now - self.max_wait_s) * self.rate_hz + TICK_EPS)
        last_tick = min(max(self._covered_until(b, s), waited) for b, s in zip(self.buffers, self.specs))
        if last_tick < self.next_tick:  # nothing new is ready (hold runs are updated when frames go out)
            return empty
        events = self._update_holds(last_tick)
        reset = None
        for buffer, spec in zip(self.buffers, self.specs):
            if buffer.hold_start is not None and last_tick - buffer.hold_start + 1 > self.max_hold_ticks:
                last_tick = buffer.hold_start + self.max_hold_ticks - 1
                reset = (buffer, spec)
        aligned = empty
        if last_tick >= self.next_tick:
            aligned = Aligned(self.next_tick, self._frames(self.next_tick, last_tick))
            self.next_tick, self.emitted_until, self.last_emitted = last_tick + 1, last_tick / self.rate_hz, last_tick
            self._prune()
        if reset is not None:
            events.append(self._reset(*reset))
        aligned.events = events
        return aligned

    def _covered_until(self, buffer: _Buffer, spec: StreamSpec) -> int:
        """The last tick before the stream's next sample is due (its newest sample's time plus one period)."""
        return math.ceil((buffer.newest + spec.period_s) * self.rate_hz - DUE_EPS) - 1

    def _update_holds(self, last_tick: int) -> list[AlignmentEvent]:
        """End the hold runs the data has caught up with (one `held` event each); start those that begin by last_tick."""
        events = []
        for buffer, spec in zip(self.buffers, self.specs):
            stale = max(self._covered_until(buffer, spec) + 1, self.next_tick)
            if buffer.hold_start is not None and stale > self.next_tick:  # the stream covers the next tick again
                events.append(AlignmentEvent(spec.name, "held", buffer.hold_start, self.next_tick - buffer.hold_start))
                buffer.hold_start = None
            if buffer.hold_start is None and stale <= last_tick:
                buffer.hold_start = stale
        return events

    def _frames(self, first: int, last: int) -> np.ndarray:
        ticks_s = np.arange(first, last + 1) / self.rate_hz
        columns = [sample_and_hold(ticks_s, b.times, b.values) for b in self.buffers]
        return np.concatenate(columns, axis=1).astype(np.float32)

    def _prune(self) -> None:
        """Keep, per stream, the samples from the one at or before the newest emitted tick on."""
        for buffer in self.buffers:
            keep = max(0, int(np.searchsorted(buffer.times, self.emitted_until, side="right")) - 1)
            if keep:
                buffer.times, buffer.values = buffer.times[keep:], buffer.values[keep:]

    def _reset(self, silent: _Buffer, spec: StreamSpec) -> AlignmentEvent:
        """A stream silent past max_hold_s: stop, forget its old samples, restart at its first new one."""
        event = AlignmentEvent(spec.name, "reset", silent.hold_start, self.max_hold_ticks)
        silent.times, silent.values = silent.times[:0], silent.values[:0]
        for buffer in self.buffers:
            buffer.hold_start = None
        self.next_tick = None
        return event
