"""The bridge's mapping file (docs/lsl.md "Mapping file"): which LSL streams feed which model channels.

    {"model": "focalgatednet",
     "streams": [{"name": "Trigno EMG", "type": "EMG",
                  "channels": [{"index": 0, "channel": "gastrocmed", "scale": 1000.0}, ...]},
                 {"type": "Goniometer", "source_id": "gon-42",
                  "channels": [{"index": 2, "channel": "knee_sagittal", "knee_sign": -1}]}]}

Every error names the file and the field (`mapping.json: streams[1].channels[0].index: ...`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class MappingError(ValueError):
    """A mapping file that cannot be used; the message names the file and the field."""


class ChannelMap(BaseModel):
    model_config = ConfigDict(extra="forbid")

    index: int = Field(ge=0, description="channel index in the LSL stream")
    channel: str = Field(min_length=1, description="the model's (schema's) channel it feeds")
    scale: float = Field(1.0, description="multiplies the LSL value into the model channel's unit (e.g. 1000 for V -> mV)")
    knee_sign: Literal[1, -1] = Field(1, description="-1 when the device reports knee flexion negative (kneecast: positive)")

    @model_validator(mode="after")
    def _nonzero_scale(self) -> "ChannelMap":
        if self.scale == 0 or not np.isfinite(self.scale):
            raise ValueError(f"scale must be finite and non-zero, got {self.scale}")
        return self

    @property
    def gain(self) -> float:
        return self.scale * self.knee_sign


class StreamMap(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    type: str | None = None
    source_id: str | None = None
    interpolation: Literal["hold"] = Field("hold", description="always sample-and-hold: a frame never depends on a "
                                           "later sample (docs/lsl.md, Alignment); kept so old files get a clear error")
    rate_hz: float | None = Field(None, gt=0, description="needed only for streams whose nominal rate is 0 (irregular)")
    channels: list[ChannelMap] = Field(min_length=1)

    @field_validator("interpolation", mode="before")
    @classmethod
    def _causal(cls, value):
        if value != "hold":
            raise ValueError(f"{value!r}: only 'hold' (sample-and-hold) is supported; 'linear' interpolation would make "
                             "each frame depend on the stream's next sample, a look-ahead a live forecast does not have")
        return value

    @model_validator(mode="after")
    def _selects_a_stream(self) -> "StreamMap":
        if not (self.name or self.type or self.source_id):
            raise ValueError("give at least one of name, type, source_id to pick the LSL stream")
        indices = [c.index for c in self.channels]
        twice = sorted({i for i in indices if indices.count(i) > 1})
        if twice:
            raise ValueError(f"channel indices {twice} are mapped more than once")
        return self

    def predicate(self) -> str:
        """The XPath predicate liblsl resolves the stream by."""
        parts = [f"{key}='{value}'" for key, value in (("name", self.name), ("type", self.type), ("source_id", self.source_id)) if value]
        return " and ".join(parts)

    def describe(self) -> str:
        return " ".join(f"{key}={value!r}" for key, value in (("name", self.name), ("type", self.type), ("source_id", self.source_id)) if value)


class Mapping(BaseModel):
    model_config = ConfigDict(extra="forbid")

    model: str | None = Field(None, description="the served model to stream to (default: the server's default)")
    version: int | None = None
    streams: list[StreamMap] = Field(min_length=1)

    @model_validator(mode="after")
    def _each_channel_once(self) -> "Mapping":
        names = [c.channel for s in self.streams for c in s.channels]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"model channels {twice} are fed by more than one stream channel")
        return self

    @property
    def channels(self) -> list[str]:
        """The aligned frame's channel order: the streams' channels in the order of the file."""
        return [c.channel for s in self.streams for c in s.channels]

    def check_model(self, model_channels: list[str], where: str) -> None:
        """Every model channel is fed, and nothing else."""
        unknown = [c for c in self.channels if c not in model_channels]
        missing = [c for c in model_channels if c not in self.channels]
        if unknown:
            raise MappingError(f"{where}: channels {unknown} are not channels of the model (it reads {model_channels})")
        if missing:
            raise MappingError(f"{where}: the model's channels {missing} are not mapped; every model channel needs one stream channel")


def load_mapping(path: str | Path) -> Mapping:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise MappingError(f"{path}: cannot read the mapping file ({error.strerror})") from None
    try:
        return Mapping.model_validate_json(text)
    except ValidationError as error:
        first = error.errors(include_url=False)[0]
        where = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in first["loc"]).lstrip(".")
        message = first["msg"].removeprefix("Value error, ")
        if first["type"] == "json_invalid":
            raise MappingError(f"{path}: not JSON ({message})") from None
        raise MappingError(f"{path}: {where or 'top level'}: {message}") from None


def write_mapping(path: str | Path, mapping: Mapping) -> None:
    Path(path).write_text(json.dumps(mapping.model_dump(exclude_none=True), indent=1) + "\n")
