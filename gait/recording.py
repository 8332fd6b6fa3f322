"""One recorded (or generated) trial: the unit that loaders return and training, export and the
replay client consume.

Every loader ends by producing `Trial`s on the schema's clock, in schema channel order and physical
units, with the knee in kneecast's convention (flexion positive), so nothing downstream needs to know
where the data came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kneecast.gait.schema import ChannelSchema


@dataclass
class Trial:
    data: np.ndarray  # [T, C] float32, schema channel order, physical units, knee flexion positive
    schema: ChannelSchema
    subject: str
    mode: str  # the recording's mode folder: levelground, ramp, stair, treadmill, ... or "generic"
    name: str  # the trial's name, e.g. levelground_ccw_normal_01_01
    sample_rate_hz: float
    notes: dict = field(default_factory=dict)  # loader remarks, e.g. {"dropped_rows": 20}

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.data.shape[1] != self.schema.n_channels:
            raise ValueError(
                f"trial {self.name!r}: data shape {self.data.shape} does not match schema "
                f"{self.schema.name!r} with {self.schema.n_channels} channels"
            )
        if self.data.dtype != np.float32:
            self.data = self.data.astype(np.float32)

    def __len__(self) -> int:
        return len(self.data)

    @property
    def duration_s(self) -> float:
        return len(self.data) / self.sample_rate_hz

    @property
    def target(self) -> np.ndarray:
        """The knee angle (the forecast target), a view into `data`."""
        return self.data[:, self.schema.target_index]

    def channel(self, name: str) -> np.ndarray:
        return self.data[:, self.schema.index(name)]
