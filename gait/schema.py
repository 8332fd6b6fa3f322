"""The sensor channel schema: which channels a model reads, in which order, units and native rates.

The schema is data (`gait/schemas/*.json`), not code: a user's exoskeleton with other sensors brings
its own JSON file. Training, export and the model manifest all take channel order from here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

SCHEMA_DIR = Path(__file__).with_name("schemas")
GROUPS = ("emg", "gon", "imu")
# kneecast's own convention for the knee angle it predicts: flexion is positive degrees.
KNEE_FLEXION_POSITIVE = "positive"


@dataclass(frozen=True)
class Channel:
    name: str
    group: str  # "emg" | "gon" | "imu": also the Camargo sensor folder it is read from
    unit: str
    rate_hz: float  # native rate in the source recording; loaders resample to the schema rate
    note: str = ""


@dataclass(frozen=True)
class ChannelSchema:
    name: str
    sample_rate_hz: float
    channels: tuple[Channel, ...]
    target: str  # the channel that is forecast; it is also an input
    knee_flexion: str = KNEE_FLEXION_POSITIVE  # sign convention of the target in this schema
    description: str = ""

    def __post_init__(self) -> None:
        names = self.names
        if len(set(names)) != len(names):
            dupes = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"schema {self.name!r}: duplicate channel names {dupes}")
        if self.target not in names:
            raise ValueError(f"schema {self.name!r}: target {self.target!r} is not one of its channels")
        for channel in self.channels:
            if channel.group not in GROUPS:
                raise ValueError(f"schema {self.name!r}: channel {channel.name!r} has unknown group {channel.group!r}")

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.channels]

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def target_index(self) -> int:
        return self.names.index(self.target)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def by_group(self, group: str) -> list[Channel]:
        return [c for c in self.channels if c.group == group]

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "description": self.description,
            "sample_rate_hz": self.sample_rate_hz,
            "target": {"channel": self.target, "knee_flexion": self.knee_flexion},
            "channels": [
                {"name": c.name, "group": c.group, "unit": c.unit, "rate_hz": c.rate_hz, **({"note": c.note} if c.note else {})}
                for c in self.channels
            ],
        }

    @classmethod
    def from_dict(cls, data: dict) -> "ChannelSchema":
        target = data["target"]
        return cls(
            name=data["name"],
            description=data.get("description", ""),
            sample_rate_hz=float(data["sample_rate_hz"]),
            channels=tuple(Channel(**c) for c in data["channels"]),
            target=target["channel"],
            knee_flexion=target.get("knee_flexion", KNEE_FLEXION_POSITIVE),
        )

    @classmethod
    def load(cls, name_or_path: str | Path) -> "ChannelSchema":
        """A bundled schema by name (`paper40`) or a user's JSON file by path."""
        path = Path(name_or_path)
        if not path.suffix:
            path = SCHEMA_DIR / f"{name_or_path}.json"
        if not path.is_file():
            bundled = sorted(p.stem for p in SCHEMA_DIR.glob("*.json"))
            raise ValueError(f"{path}: no such schema file (bundled schemas: {', '.join(bundled)})")
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise ValueError(f"{path}: not a channel schema ({type(error).__name__}: {error})") from None
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None


def paper_schema() -> ChannelSchema:
    """The paper's 40 channels: 11 EMG, 5 goniometer, 24 IMU, knee_sagittal the target."""
    return ChannelSchema.load("paper40")
