"""`kneecast lsl`: LSL streams in, aligned onto the model's clock, streamed to /v1/stream, forecasts out
as an LSL outlet of type `KneeForecast` (docs/lsl.md).

One asyncio loop: every `poll_s` it pulls what each inlet has (non-blocking), maps each stream's
timestamps onto this machine's LSL clock with the inlet's `time_correction` (re-measured every
`TIME_CORRECTION_EVERY_S` in a worker thread), pushes the mapped channels into the aligner
(kneecast.gait.alignment) and sends the frames it releases as one binary message. Frame seq k is LSL
time k / sample_rate_hz; each forecast is pushed with the timestamp of the frame it was computed from.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

import numpy as np

from kneecast.clients.bridge import BridgeStats, ForwardingSession, MappingError, StopRule
from kneecast.clients.stream import Prediction, StreamClient
from kneecast.gait.alignment import Aligner, StreamSpec

from .mapping import Mapping

log = logging.getLogger("kneecast.lsl")
TIME_CORRECTION_EVERY_S = 2.0  # liblsl re-measures its offsets on this scale; 100 ppm x 2 s = 0.2 ms steps
FORECAST_TYPE = "KneeForecast"


@dataclass
class Input:
    """One resolved stream: its inlet, the columns it feeds and their gains."""

    spec: StreamSpec
    inlet: object
    columns: np.ndarray
    gains: np.ndarray
    offset_s: float = 0.0  # time_correction: add to the stream's timestamps for this machine's LSL time


def resolve(mapping: Mapping, where: str, timeout_s: float = 5.0) -> list[Input]:
    """Find and open every mapped stream (blocking); errors name the mapping file and the stream's entry."""
    import pylsl

    inputs = []
    for i, stream in enumerate(mapping.streams):
        found = pylsl.resolve_bypred(stream.predicate(), 1, timeout_s)
        if not found:
            raise MappingError(f"{where}: streams[{i}] ({stream.describe()}): no LSL stream found within {timeout_s:g} s")
        info = found[0]
        for j, channel in enumerate(stream.channels):
            if channel.index >= info.channel_count():
                raise MappingError(f"{where}: streams[{i}].channels[{j}].index: {channel.index}, but the stream "
                                   f"{info.name()!r} has {info.channel_count()} channels")  # fmt: skip
        rate = stream.rate_hz or info.nominal_srate()
        if rate <= 0:
            raise MappingError(f"{where}: streams[{i}] ({info.name()!r}) has an irregular rate; give its rate_hz")
        inlet = pylsl.StreamInlet(info, max_buflen=10, recover=True)
        inlet.open_stream(timeout_s)
        name = info.name() if info.name() not in [entry.spec.name for entry in inputs] else f"{info.name()}#{i}"
        spec = StreamSpec(name, rate, len(stream.channels))
        inputs.append(Input(spec, inlet, np.array([c.index for c in stream.channels]), np.array([c.gain for c in stream.channels])))
    return inputs


def forecast_outlet(name: str, model: str, version: int, horizons_ms: list[float], rate_hz: float):
    """The `KneeForecast` outlet: one channel per horizon, the timing rule in its metadata."""
    import pylsl

    info = pylsl.StreamInfo(name, FORECAST_TYPE, len(horizons_ms), rate_hz, "float32", f"{name}-{model}-{version}")
    desc = info.desc()
    desc.append_child_value("model", model)
    desc.append_child_value("model_version", str(version))
    desc.append_child_value("timestamp", "LSL time t of the last input frame the forecast was computed from")
    desc.append_child_value("predicted_time", "channel k forecasts the knee angle at t + horizon_ms(k) / 1000")
    channels = desc.append_child("channels")
    for h in horizons_ms:
        channel = channels.append_child("channel")
        channel.append_child_value("label", f"knee_angle_t+{h:g}ms")
        channel.append_child_value("unit", "degrees")
        channel.append_child_value("horizon_ms", f"{h:g}")
        channel.append_child_value("description", "knee flexion, positive")
    return pylsl.StreamOutlet(info)


class Bridge(ForwardingSession):
    def __init__(self, mapping: Mapping, url: str, *, where: str = "mapping", stride: int = 10,
                 horizons_ms: list[float] | None = None, token: str | None = None, outlet_name: str = "kneecast-forecast",
                 max_wait_ms: float | None = None, max_hold_ms: float = 1000.0, resolve_timeout_s: float = 5.0,
                 poll_s: float = 0.001, record: bool = False):
        self.mapping, self.url, self.where = mapping, url, where
        self.stride, self.horizons_ms, self.token, self.outlet_name = stride, horizons_ms, token, outlet_name
        self.max_wait_ms, self.max_hold_ms = max_wait_ms, max_hold_ms
        super().__init__(record)
        self.resolve_timeout_s, self.poll_s = resolve_timeout_s, poll_s

    async def run(self, duration_s: float | None = None, idle_stop_s: float | None = None,
                  started: asyncio.Event | None = None) -> BridgeStats:
        """Bridge until duration_s after the start, or until no sample came for idle_stop_s (after the first)."""
        import pylsl

        loop = asyncio.get_running_loop()
        self.mapping.check_served(self.url, self.where, self.token)
        inputs = await loop.run_in_executor(None, resolve, self.mapping, self.where, self.resolve_timeout_s)
        for entry in inputs:
            entry.offset_s = await loop.run_in_executor(None, entry.inlet.time_correction, self.resolve_timeout_s)
        specs = [entry.spec for entry in inputs]
        async with StreamClient(self.url, token=self.token) as client:
            ready = await client.start(self.mapping.channels, stride=self.stride, horizons_ms=self.horizons_ms,
                                       encoding="binary", model=self.mapping.model, version=self.mapping.version)  # fmt: skip
            rate = ready.sample_rate_hz
            aligner = Aligner(specs, rate, None if self.max_wait_ms is None else self.max_wait_ms / 1000, self.max_hold_ms / 1000)
            outlet = forecast_outlet(self.outlet_name, ready.model, ready.version, ready.horizons_ms, rate / ready.stride)
            self.stats = BridgeStats(channels=list(ready.channels), specs=specs, sample_rate_hz=rate, seq_len=ready.seq_len,
                                     horizons_ms=list(ready.horizons_ms), model=ready.model,
                                     pulled=[[] for _ in inputs])  # fmt: skip
            log.info("bridging %s -> %s (model %s v%s), forecasts on LSL outlet %r", [s.name for s in specs], self.url,
                     ready.model, ready.version, self.outlet_name)  # fmt: skip
            for entry in inputs:  # start from now: the backlog an outlet sends a new inlet is history, not a stream
                entry.inlet.flush()
            def publish(message: Prediction) -> float:  # timestamped with its frame's LSL time
                outlet.push_sample(message.knee_angle_deg, message.seq / rate)
                return pylsl.local_clock()

            receiver = asyncio.create_task(self.receive(client, publish))
            correction = asyncio.create_task(self.refresh_time_corrections(inputs))
            if started is not None:
                started.set()
            try:
                await self.pump(client, inputs, aligner, ready.limits.max_frames_per_message, duration_s, idle_stop_s)
                await asyncio.sleep(0.5)  # the last forecasts
            finally:
                correction.cancel()
                receiver.cancel()
        return self.stats

    async def pump(self, client: StreamClient, inputs: list[Input], aligner: Aligner, max_frames: int,
                   duration_s: float | None, idle_stop_s: float | None) -> None:
        """Pull, align, send: the bridge's one loop."""
        stop, newest = StopRule(duration_s, idle_stop_s), -np.inf
        while not stop.reached():
            for k, entry in enumerate(inputs):
                samples, stamps = entry.inlet.pull_chunk(timeout=0.0)
                if not stamps:
                    continue
                times = np.asarray(stamps) + entry.offset_s
                values = np.asarray(samples, dtype=np.float64)[:, entry.columns] * entry.gains
                self.note(aligner.push(k, times, values))
                if self.record:
                    self.stats.pulled[k].append((times, values))
                newest = max(newest, float(times[-1]))
                stop.data()
            await self.send(client, aligner.advance(), max_frames, newest)
            await asyncio.sleep(self.poll_s)

    async def refresh_time_corrections(self, inputs: list[Input]) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(TIME_CORRECTION_EVERY_S)
            for entry in inputs:
                try:
                    entry.offset_s = await loop.run_in_executor(None, entry.inlet.time_correction, 1.0)
                except Exception as error:  # a lost stream: keep the last offset, liblsl recovers the inlet
                    log.warning("time_correction of %r: %s", entry.spec.name, error)
