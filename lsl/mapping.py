"""The bridge's mapping file (docs/lsl.md "Mapping file"): which LSL streams feed which model channels.

    {"model": "focalgatednet",
     "streams": [{"name": "Trigno EMG", "type": "EMG",
                  "channels": [{"index": 0, "channel": "gastrocmed", "scale": 1000.0}, ...]},
                 {"type": "Goniometer", "source_id": "gon-42",
                  "channels": [{"index": 2, "channel": "knee_sagittal", "knee_sign": -1}]}]}

Every error names the file and the field (`mapping.json: streams[1].channels[0].index: ...`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from kneecast.clients.bridge import ChannelSet, ScaledChannel, load_mapping_file


class ChannelMap(ScaledChannel):
    index: int = Field(ge=0, description="channel index in the LSL stream")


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


class Mapping(ChannelSet):
    streams: list[StreamMap] = Field(min_length=1)

    @property
    def channels(self) -> list[str]:
        """The aligned frame's channel order: the streams' channels in the order of the file."""
        return [c.channel for s in self.streams for c in s.channels]


def load_mapping(path: str | Path) -> Mapping:
    return load_mapping_file(path, Mapping)
