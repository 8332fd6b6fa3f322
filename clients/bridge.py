"""What the bridges from lab middleware share (kneecast.lsl for Lab Streaming Layer, kneecast.ros2 for
ROS 2): the mapping file's model channels and gains, and the session side: aligned frames out to
/v1/stream, forecasts back, each with the bridge's own latency.

A bridge subclass pulls samples from its middleware, pushes them into a `gait.alignment.Aligner`,
and hands what `advance()` releases to `ForwardingSession.send`; it publishes each forecast its own
way from `on_prediction`.
"""

from __future__ import annotations

import bisect
import json
import time
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from kneecast.clients.stream import KneecastError, Notice, Prediction, StreamClient, read_messages
from kneecast.gait.alignment import Aligned, AlignmentEvent, StreamSpec

log = logging.getLogger("kneecast.bridge")


class MappingError(ValueError):
    """A mapping file that cannot be used; the message names the file and the field."""


class ScaledChannel(BaseModel):
    """One model channel fed by one source value, times its gain: the part every bridge's mapping shares."""

    model_config = ConfigDict(extra="forbid")

    channel: str = Field(min_length=1, description="the model's (schema's) channel it feeds")
    scale: float = Field(1.0, description="multiplies the source value into the model channel's unit (e.g. 1000 for V -> mV)")
    knee_sign: Literal[1, -1] = Field(1, description="-1 when the device reports knee flexion negative (kneecast: positive)")

    @model_validator(mode="after")
    def _nonzero_scale(self):
        if self.scale == 0 or not np.isfinite(self.scale):
            raise ValueError(f"scale must be finite and non-zero, got {self.scale}")
        return self

    @property
    def gain(self) -> float:
        return self.scale * self.knee_sign


class ChannelSet(BaseModel):
    """A mapping's model channels, each fed once, checked against the served model's: what the LSL and the
    ROS 2 mapping files share. Subclasses list their sources and say which channels they feed."""

    model_config = ConfigDict(extra="forbid")

    model: str | None = Field(None, description="the served model to stream to (default: the server's default)")
    version: int | None = None

    @property
    def channels(self) -> list[str]:
        raise NotImplementedError

    @model_validator(mode="after")
    def _each_channel_once(self):
        names = self.channels
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"model channels {twice} are fed by more than one stream channel")
        return self

    def check_served(self, url: str, where: str, token: str | None = None) -> None:
        """The mapping against the served model's channels, before any stream is opened."""
        from kneecast.clients.http import models

        served = models(url, token=token)
        chosen = [m for m in served if self.model in (None, m["name"]) and self.version in (None, m["version"])]
        if not chosen:
            raise MappingError(f"{where}: model: {self.model!r} is not served by {url} "
                               f"(it serves {[m['name'] for m in served]})")  # fmt: skip
        if self.model is not None or len(chosen) == 1:
            self.check_model([c["name"] for c in chosen[0]["manifest"]["channels"]], where)

    def check_model(self, model_channels: list[str], where: str) -> None:
        """Every model channel is fed, and nothing else."""
        unknown = [c for c in self.channels if c not in model_channels]
        missing = [c for c in model_channels if c not in self.channels]
        if unknown:
            raise MappingError(f"{where}: channels {unknown} are not channels of the model (it reads {model_channels})")
        if missing:
            raise MappingError(f"{where}: the model's channels {missing} are not mapped; every model channel needs one stream channel")


def load_mapping_file(path: str | Path, kind: type[ChannelSet]) -> ChannelSet:
    """A mapping file read and validated; every error names the file and the field."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise MappingError(f"{path}: cannot read the mapping file ({error.strerror})") from None
    try:
        return kind.model_validate_json(text)
    except ValidationError as error:
        first = error.errors(include_url=False)[0]
        where = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in first["loc"]).lstrip(".")
        message = first["msg"].removeprefix("Value error, ")
        if first["type"] == "json_invalid":
            raise MappingError(f"{path}: not JSON ({message})") from None
        raise MappingError(f"{path}: {where or 'top level'}: {message}") from None


def write_mapping(path: str | Path, mapping: ChannelSet) -> None:
    Path(path).write_text(json.dumps(mapping.model_dump(exclude_none=True), indent=1) + "\n")


@dataclass
class BridgeStats:
    """What one run did; `pulled`/`sent` are filled only with record=True (the benches' offline checks).
    The per-sample series stay out of repr: CPython 3.11's asyncio.run formats the finished task, its
    result included, while restoring the SIGINT handler, and printing them cost seconds of CPU."""

    frames_sent: int = 0
    forecasts: int = 0
    stale_replaced: int = 0  # windows the server dropped for a fresher one of this session (frames that came in a burst)
    events: list = field(default_factory=list)  # AlignmentEvents, and the server's gap messages (dicts)
    notices: list[str] = field(default_factory=list)  # what the bridge told its user about its inputs
    errors: dict = field(default_factory=dict)
    bridge_latency_ms: list[float] = field(default_factory=list, repr=False)  # newest sample -> forecast published, less the service's total
    service_total_ms: list[float] = field(default_factory=list, repr=False)
    forecasts_log: list[tuple[int, list[float]]] = field(default_factory=list, repr=False)  # (seq, knee angles per horizon)
    pulled: list[list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=list, repr=False)  # per stream: (clock times, mapped values)
    sent: list[tuple[int, np.ndarray]] = field(default_factory=list, repr=False)  # (first seq, frames)
    channels: list[str] = field(default_factory=list)  # the aligned frame's channel order
    specs: list[StreamSpec] = field(default_factory=list)
    sample_rate_hz: float = 0.0
    seq_len: int = 0
    horizons_ms: list[float] = field(default_factory=list)
    model: str = ""


class StopRule:
    """When a bridge's loop ends: `duration_s` after it began, or `idle_stop_s` without a sample after the first."""

    def __init__(self, duration_s: float | None, idle_stop_s: float | None):
        self.duration_s, self.idle_stop_s = duration_s, idle_stop_s
        self.begin = self.last_data = time.monotonic()
        self.got_data = False

    def data(self) -> None:
        self.got_data, self.last_data = True, time.monotonic()

    def reached(self) -> bool:
        now = time.monotonic()
        if self.duration_s is not None and now - self.begin >= self.duration_s:
            return True
        return self.idle_stop_s is not None and self.got_data and now - self.last_data >= self.idle_stop_s


class ForwardingSession:
    """The session half of a bridge: aligned frames sent in messages the server accepts, and for each
    forecast the bridge's latency beyond the service's own (newest sample in -> forecast published)."""

    def __init__(self, record: bool = False):
        self.record = record
        self.stats = BridgeStats()
        self.sent_index: list[tuple[int, float]] = []  # (last seq of a message, newest sample time when it was sent)

    def note(self, events: list[AlignmentEvent]) -> None:
        for event in events:
            log.warning("stream %r: %s, %d %s at frame %d", event.stream, event.action, event.frames,
                        "samples" if event.action == "dropped" else "frames", event.seq)  # fmt: skip
        self.stats.events += events

    def notice(self, text: str) -> None:
        """Tell the user about an input, once per distinct text; the bridge keeps running."""
        if text not in self.stats.notices:
            log.warning("%s", text)
            self.stats.notices.append(text)

    async def send(self, client: StreamClient, out: Aligned, max_frames: int, newest: float) -> None:
        """The frames `advance()` released, in messages of at most `max_frames`; `newest` is the time
        (on the clock `on_prediction` is given) of the newest sample the bridge had when sending."""
        self.note(out.events)
        if out.first_seq is None:
            return
        for start in range(0, len(out.frames), max_frames):
            frames = out.frames[start : start + max_frames]
            seq = out.first_seq + start
            self.sent_index.append((seq + len(frames) - 1, newest))
            await client.send_frames(frames, seq=seq)
            if self.record:
                self.stats.sent.append((seq, frames))
        self.stats.frames_sent += len(out.frames)

    def on_prediction(self, message: Prediction, published_at: float) -> None:
        """Book one forecast the bridge published at `published_at` (the `newest` clock)."""
        total = message.latency_ms.total
        newest = self.newest_before(message.seq)
        if newest is not None:
            self.stats.bridge_latency_ms.append((published_at - newest) * 1e3 - total)
        self.stats.service_total_ms.append(total)
        self.stats.forecasts += 1
        self.stats.stale_replaced += message.stale_replaced
        self.stats.forecasts_log.append((message.seq, message.knee_angle_deg))

    def newest_before(self, seq: int) -> float | None:
        """The newest sample time when the message holding frame `seq` was sent."""
        i = bisect.bisect_left(self.sent_index, (seq, -np.inf))
        del self.sent_index[:i]  # forecasts come in increasing seq: older messages are done with
        return self.sent_index[0][1] if self.sent_index else None


    async def receive(self, client: StreamClient, publish: Callable[[Prediction], float]) -> None:
        """Each forecast to `publish` (which returns when it published, on the `newest` clock); server
        errors counted and logged, `gap` messages kept with the alignment events; the session goes on."""

        def on_error(error: KneecastError) -> None:
            self.stats.errors[error.code] = self.stats.errors.get(error.code, 0) + 1
            log.error("server: %s", error)

        def on_message(message) -> None:
            if isinstance(message, Prediction):
                self.on_prediction(message, publish(message))
            elif isinstance(message, Notice) and message.type == "gap":
                self.stats.events.append(message.model_dump())
                log.warning("server: %s", message.model_dump())

        await read_messages(client, on_message, on_error)
