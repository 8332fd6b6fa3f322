"""The open-loop load test: N sessions streaming on a fixed clock, latency from the schedule.

Open loop, so no coordinated omission: each session's sender sends message k at its SCHEDULED time
`t0 + k * chunk / rate` whether or not the server has kept up; when the sender itself falls behind
it sends at once, and the lateness counts against the latency. A forecast for frame `seq` is timed
from the scheduled send time of the message that carried frame `seq` (the frame that completed the
window) to the forecast's arrival here, or from its actual send when the event loop woke up early
and sent it before its scheduled time: always the earlier, so the figure never flatters. Sessions
are phase-shifted evenly over one message period, as independent devices would be, unless `aligned`
asks for the worst case of all sending in the same millisecond.

Bounded: every session sends exactly `duration * rate / chunk` messages, then waits at most `drain_s`
for the forecasts still due; the whole run has a hard deadline on top of that.

Phases (`loadtest --chaos`): a run's timeline may be cut into named stretches, each forecast tallied
in the one where its completing message was scheduled, so one continuous run gives the figures of
its quiet and its hostile stretches side by side.
"""

from __future__ import annotations

import asyncio
import bisect
import json
import time
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np
from hdrh.histogram import HdrHistogram

from kneecast.clients.stream import BINARY_HEADER, KneecastError, Prediction, StreamClient, drain, read_messages

# HDR histogram range: 1 us .. 60 s at 3 significant digits.
HIST_MIN_US, HIST_MAX_US, HIST_DIGITS = 1, 60_000_000, 3
PERCENTILES = (50.0, 90.0, 99.0, 99.9)


@dataclass(frozen=True)
class LoadConfig:
    url: str
    sessions: int = 1
    duration_s: float = 10.0
    chunk: int = 10  # frames per message
    rate_hz: float = 1000.0  # frames per second per session
    stride: int = 10  # frames between forecasts
    encoding: str = "binary"
    horizons_ms: tuple[float, ...] | None = None
    drain_s: float = 2.0
    token: str | None = None
    aligned: bool = False  # every session sends at the same instant (default: staggered over a period)

    def __post_init__(self) -> None:
        if self.sessions < 1 or self.duration_s <= 0 or self.chunk < 1 or self.rate_hz <= 0 or self.stride < 1:
            raise ValueError(f"invalid load-test configuration {self}")
        if self.encoding not in ("json", "binary"):
            raise ValueError(f"encoding must be json or binary, got {self.encoding!r}")

    @property
    def messages_per_session(self) -> int:
        return max(1, int(self.duration_s * self.rate_hz / self.chunk))

    @property
    def period_s(self) -> float:
        return self.chunk / self.rate_hz


def new_histogram() -> HdrHistogram:
    return HdrHistogram(HIST_MIN_US, HIST_MAX_US, HIST_DIGITS)


def summarise(hist: HdrHistogram) -> dict:
    """Percentiles of a microsecond histogram, in ms."""
    if hist.get_total_count() == 0:
        return {"count": 0, **{f"p{p:g}": None for p in PERCENTILES}, "max": None, "mean": None}
    return {"count": hist.get_total_count(),
            **{f"p{p:g}": hist.get_value_at_percentile(p) / 1000.0 for p in PERCENTILES},
            "max": hist.get_max_value() / 1000.0, "mean": hist.get_mean_value() / 1000.0}


class FramePayloads:
    """Frame data, pre-encoded per message slot, so the sender's hot loop only adds a header/seq."""

    def __init__(self, frames: np.ndarray, chunk: int, encoding: str):
        frames = np.ascontiguousarray(frames, dtype="<f4")
        n_slots = len(frames) // chunk
        if n_slots < 1:
            raise ValueError(f"need at least {chunk} frames of data, got {len(frames)}")
        blocks = [frames[i * chunk:(i + 1) * chunk] for i in range(n_slots)]
        self.chunk, self.encoding = chunk, encoding
        if encoding == "binary":
            self.blocks = [b.tobytes() for b in blocks]
        else:
            self.blocks = [json.dumps(b.tolist()) for b in blocks]

    def message(self, k: int) -> bytes | str:
        block = self.blocks[k % len(self.blocks)]
        seq = k * self.chunk
        if self.encoding == "binary":
            return BINARY_HEADER.pack(seq, self.chunk) + block
        return '{"type":"frames","seq":%d,"data":%s}' % (seq, block)


@dataclass(frozen=True)
class Phase:
    """A stretch of a run's timeline (time.perf_counter seconds) whose forecasts are tallied apart: a
    forecast belongs to the phase in which the message completing its window was scheduled."""

    name: str
    start: float
    end: float


@dataclass
class PhaseTally:
    """One phase's forecasts. Each latency is split in two: `in_server`, the server's own figure (from the
    message completing the window read to the forecast written, PROTOCOL `latency_ms.total`), and
    `outside_server`, the rest (the message in transit and waiting to be read, the forecast in transit)."""

    histogram: HdrHistogram = field(default_factory=new_histogram)
    in_server: HdrHistogram = field(default_factory=new_histogram)
    outside_server: HdrHistogram = field(default_factory=new_histogram)
    forecasts: int = 0
    expected_forecasts: int = 0
    stale_replaced: int = 0
    errors: Counter = field(default_factory=Counter)

    def record(self, latency_us: int, server_total_ms: float, stale_replaced: int) -> None:
        self.histogram.record_value(latency_us)
        in_server = int(server_total_ms * 1000.0)
        self.in_server.record_value(max(HIST_MIN_US, in_server))
        self.outside_server.record_value(max(HIST_MIN_US, latency_us - in_server))
        self.forecasts += 1
        self.stale_replaced += stale_replaced

    def summary(self, seconds: float) -> dict:
        return {"seconds": seconds, "latency_ms": summarise(self.histogram), "forecasts": self.forecasts,
                "expected_forecasts": self.expected_forecasts, "missing_forecasts": self.expected_forecasts - self.forecasts,
                "stale_replaced": self.stale_replaced, "forecasts_per_s": self.forecasts / seconds if seconds > 0 else 0.0,
                "errors": dict(self.errors), **latency_split(self.in_server, self.outside_server)}


def latency_split(in_server: HdrHistogram, outside_server: HdrHistogram) -> dict:
    """PhaseTally's two parts of the latency, summarised."""
    return {"in_server_ms": summarise(in_server), "outside_server_ms": summarise(outside_server)}


class Timeline:
    """Which phase an instant falls in (None: between phases, not tallied); phases do not overlap."""

    def __init__(self, phases: list[Phase]):
        self.phases = sorted(phases, key=lambda phase: phase.start)
        self.starts = [phase.start for phase in self.phases]
        self.tallies = {phase.name: PhaseTally() for phase in self.phases}

    def at(self, t: float) -> PhaseTally | None:
        i = bisect.bisect_right(self.starts, t) - 1
        if i >= 0 and t < self.phases[i].end:
            return self.tallies[self.phases[i].name]
        return None

    def summaries(self) -> dict:
        return {phase.name: self.tallies[phase.name].summary(phase.end - phase.start) for phase in self.phases}


@dataclass
class SessionResult:
    messages_sent: int = 0
    frames_sent: int = 0
    forecasts: int = 0
    expected_forecasts: int = 0
    stale_replaced: int = 0  # as the server reports them in each prediction
    errors: Counter = field(default_factory=Counter)
    max_send_lag_ms: float = 0.0  # how far behind its own schedule the sender ever was


async def run_session(config: LoadConfig, payloads: FramePayloads, t0: float, latency: HdrHistogram,
                      server_latency: HdrHistogram, timeline: Timeline | None = None) -> SessionResult:
    """One session: start, send on schedule, receive concurrently, drain, close; with a timeline,
    each forecast, expected forecast and error is also tallied in its phase."""
    result = SessionResult()

    def error(code: str) -> None:
        result.errors[code] += 1
        if timeline and (tally := timeline.at(time.perf_counter())):
            tally.errors[code] += 1

    period = config.period_s
    n_messages = config.messages_per_session
    client = StreamClient(config.url, token=config.token)
    try:
        await client.connect()
        ready = await client.start(stride=config.stride, encoding=config.encoding,
                                   horizons_ms=list(config.horizons_ms) if config.horizons_ms else None)
    except KneecastError as failure:
        error(failure.code)
        return result
    seq_len = ready.seq_len
    last_seq = n_messages * config.chunk - 1
    n_frames = n_messages * config.chunk
    result.expected_forecasts = max(0, (n_frames - seq_len) // config.stride + 1)

    # When message k's latency clock starts: the earlier of its scheduled time (a late send counts
    # against the latency) and its actual send (should the event loop's ~1 ms timers wake it early).
    scheduled = t0 + np.arange(n_messages) * period
    starts = scheduled.copy()
    if timeline:
        for window_end in range(seq_len - 1, n_frames, config.stride):
            if tally := timeline.at(scheduled[window_end // config.chunk]):
                tally.expected_forecasts += 1

    async def sender() -> None:
        try:
            for k in range(n_messages):
                delay = starts[k] - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                else:
                    result.max_send_lag_ms = max(result.max_send_lag_ms, -delay * 1000.0)
                starts[k] = min(starts[k], time.perf_counter())
                await client.send_raw(payloads.message(k))
                result.messages_sent += 1
                result.frames_sent += config.chunk
        except KneecastError as failure:
            error(failure.code)

    def on_message(message) -> bool:
        if not isinstance(message, Prediction):
            return False
        k = message.seq // config.chunk
        value = max(HIST_MIN_US, int((message.received_at - starts[k]) * 1e6))
        latency.record_value(value)
        total = message.latency_ms.total
        server_latency.record_value(max(HIST_MIN_US, int(total * 1000.0)))
        result.forecasts += 1
        result.stale_replaced += message.stale_replaced
        if timeline and (tally := timeline.at(scheduled[k])):
            tally.record(value, total, message.stale_replaced)
        return message.seq + config.stride > last_seq  # the last forecast this session can produce

    receive_task = asyncio.create_task(read_messages(client, on_message, lambda failure: error(failure.code)))
    await sender()
    await drain(receive_task, config.drain_s)
    await client.close()
    return result


async def run_load(config: LoadConfig, frames: np.ndarray, start_at: float | None = None, phases: list[Phase] = ()) -> dict:
    """Run all sessions at once; returns the client-side figures (no server metrics here). The clock
    starts at `start_at` (perf_counter; default: in 0.5 s, time for every session to connect); with
    `phases`, the result's "phases" tallies each apart, and "_phase_tallies" holds their PhaseTally."""
    payloads = FramePayloads(frames, config.chunk, config.encoding)
    latency, server_latency = new_histogram(), new_histogram()
    timeline = Timeline(list(phases)) if phases else None
    start_at = time.perf_counter() + 0.5 if start_at is None else start_at
    stagger = 0.0 if config.aligned else config.period_s / config.sessions
    offsets = [start_at + i * stagger for i in range(config.sessions)]
    deadline = start_at - time.perf_counter() + config.duration_s + config.drain_s + 30.0
    wall0 = time.perf_counter()
    results = await asyncio.wait_for(
        asyncio.gather(*(run_session(config, payloads, t0, latency, server_latency, timeline) for t0 in offsets)), deadline)
    wall = time.perf_counter() - wall0
    errors: Counter = Counter()
    for r in results:
        errors.update(r.errors)
    forecasts = sum(r.forecasts for r in results)
    expected = sum(r.expected_forecasts for r in results)
    return {
        "config": {k: v for k, v in asdict(config).items() if k != "token"},
        "latency_ms": summarise(latency),
        "server_reported_total_ms": summarise(server_latency),
        "frames_sent": sum(r.frames_sent for r in results),
        "messages_sent": sum(r.messages_sent for r in results),
        "forecasts": forecasts,
        "expected_forecasts": expected,
        "missing_forecasts": expected - forecasts,
        "stale_replaced": sum(r.stale_replaced for r in results),
        "forecasts_per_s": forecasts / config.duration_s,
        "errors": dict(errors),
        "max_send_lag_ms": max((r.max_send_lag_ms for r in results), default=0.0),
        "wall_s": wall,
        "_histogram": latency,
        **({"phases": timeline.summaries(), "_phase_tallies": timeline.tallies}
           if timeline else {}),
    }


def frame_data(n_channels: int, seconds: float = 5.0, seed: int = 0) -> np.ndarray:
    """Realistic frames to stream: a synthetic gait trial (the values do not change the timing, but
    real-looking ones keep the server's validation honest)."""
    from kneecast.gait.synth import generate_trials

    trial = generate_trials(subjects=1, minutes=max(seconds, 1.0) / 60.0, seed=seed, modes=("levelground",))[0]
    if trial.data.shape[1] != n_channels:
        raise ValueError(f"synthetic trial has {trial.data.shape[1]} channels, the model expects {n_channels}")
    return trial.data

