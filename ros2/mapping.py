"""The ROS 2 node's mapping file (docs/ros2.md "Mapping file"): which topic and field feed which model channel.

    {"model": "focalgatednet",
     "topics": [{"topic": "/emg", "type": "std_msgs/msg/Float32MultiArray", "rate_hz": 1000,
                 "channels": [{"field": "data[0]", "channel": "gastrocmed"}, ...]},
                {"topic": "/thigh/imu", "type": "sensor_msgs/msg/Imu", "rate_hz": 200,
                 "channels": [{"field": "linear_acceleration.x", "channel": "thigh_Accel_X", "scale": 0.10197}]},
                {"topic": "/joint_states", "type": "sensor_msgs/msg/JointState", "rate_hz": 1000,
                 "channels": [{"field": "position[knee]", "channel": "knee_sagittal"}]}],
     "forecast_topic": "/kneecast/forecast"}

Fields by message type: `data[i]` (Float32MultiArray); `linear_acceleration.x|y|z`,
`angular_velocity.x|y|z`, `orientation.x|y|z|w` (Imu); `position[JOINT]`, `velocity[JOINT]`,
`effort[JOINT]` by joint name (JointState). ROS units are SI (REP 103): a JointState's position and
velocity are radians and rad/s, and the node turns them into the degrees kneecast's angles are in
before `scale`; every other field is taken as it comes, times `scale`.
Every error names the file and the field (`mapping.json: topics[1].channels[0].field: ...`).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from kneecast.clients.bridge import ChannelSet, ScaledChannel, load_mapping_file

FLOAT_ARRAY, IMU, JOINT_STATE = "std_msgs/msg/Float32MultiArray", "sensor_msgs/msg/Imu", "sensor_msgs/msg/JointState"
MESSAGE_TYPES = (FLOAT_ARRAY, IMU, JOINT_STATE)
IMU_FIELDS = [f"{v}.{a}" for v in ("linear_acceleration", "angular_velocity") for a in "xyz"] + [f"orientation.{a}" for a in "xyzw"]
ARRAY_FIELD = re.compile(r"data\[(\d+)\]$")
JOINT_FIELD = re.compile(r"(position|velocity|effort)\[([^\]]+)\]$")
RADIANS_FIELDS = ("position", "velocity")  # converted to degrees (deg/s)


class MissingValue(ValueError):
    """A message that lacks a field the mapping reads (too short an array, a joint name not in it)."""


class TopicChannel(ScaledChannel):
    field: str = Field(min_length=1, description="the message field: data[i], linear_acceleration.x, position[JOINT], ...")


class TopicMap(BaseModel):
    model_config = ConfigDict(extra="forbid")

    topic: str = Field(min_length=1)
    type: Literal[MESSAGE_TYPES] = Field(description="the topic's message type; the short form std_msgs/Float32MultiArray is accepted")
    rate_hz: float = Field(gt=0, description="the topic's nominal rate: when its next sample is due (and a headerless "
                                             "Float32MultiArray's samples are timed by their count at it)")  # fmt: skip
    reliability: Literal["best_effort", "reliable"] = Field("best_effort", description="subscription QoS: best_effort "
                                                            "matches reliable and best-effort publishers alike")  # fmt: skip
    channels: list[TopicChannel] = Field(min_length=1)

    @field_validator("type", mode="before")
    @classmethod
    def _long_form(cls, value):
        if isinstance(value, str) and value.count("/") == 1:
            value = value.replace("/", "/msg/")
        return value

    @model_validator(mode="after")
    def _fields_of_the_type(self) -> "TopicMap":
        for j, channel in enumerate(self.channels):
            if not valid_field(self.type, channel.field):
                raise ValueError(f"channels[{j}].field: {channel.field!r} is not a field of {self.type} "
                                 f"(it has {FIELD_HELP[self.type]})")  # fmt: skip
        fields = [c.field for c in self.channels]
        twice = sorted({f for f in fields if fields.count(f) > 1})
        if twice:
            raise ValueError(f"fields {twice} are mapped more than once")
        return self

    @property
    def headerless(self) -> bool:
        return self.type == FLOAT_ARRAY

    def extractor(self) -> Callable[[object], np.ndarray]:
        """msg -> the mapped channels' values [c] (float64, in the model's units); raises MissingValue."""
        gains = np.array([c.gain for c in self.channels])
        if self.type == FLOAT_ARRAY:
            index = [int(ARRAY_FIELD.match(c.field).group(1)) for c in self.channels]
            need = max(index) + 1

            def values(msg) -> np.ndarray:
                data = msg.data
                if len(data) < need:
                    raise MissingValue(f"{self.topic}: a message of {len(data)} values; the mapping reads data[{need - 1}]")
                return np.asarray(data, np.float64)[index] * gains

        elif self.type == IMU:
            paths = [c.field.split(".") for c in self.channels]

            def values(msg) -> np.ndarray:
                return np.array([getattr(getattr(msg, vector), axis) for vector, axis in paths]) * gains

        else:
            wanted = [JOINT_FIELD.match(c.field).groups() for c in self.channels]
            degrees = np.array([180 / math.pi if what in RADIANS_FIELDS else 1.0 for what, _ in wanted])

            def values(msg) -> np.ndarray:
                names, out = list(msg.name), np.empty(len(wanted))
                for k, (what, joint) in enumerate(wanted):
                    series = getattr(msg, what)
                    if joint not in names or names.index(joint) >= len(series):
                        raise MissingValue(f"{self.topic}: no {what} of joint {joint!r} in the message (joints {names})")
                    out[k] = series[names.index(joint)]
                return out * degrees * gains

        return values


FIELD_HELP = {FLOAT_ARRAY: "data[i]", IMU: ", ".join(IMU_FIELDS), JOINT_STATE: "position[JOINT], velocity[JOINT], effort[JOINT]"}


def valid_field(message_type: str, field: str) -> bool:
    if message_type == FLOAT_ARRAY:
        return ARRAY_FIELD.match(field) is not None
    if message_type == IMU:
        return field in IMU_FIELDS
    return JOINT_FIELD.match(field) is not None


class RosMapping(ChannelSet):
    topics: list[TopicMap] = Field(min_length=1)
    forecast_topic: str = Field("/kneecast/forecast", description="where each forecast is published as sensor_msgs/msg/JointState")
    frame_id: str = Field("", description="the forecasts' header.frame_id")

    @property
    def channels(self) -> list[str]:
        """The aligned frame's channel order: the topics' channels in the order of the file."""
        return [c.channel for t in self.topics for c in t.channels]

    @model_validator(mode="after")
    def _each_topic_once(self) -> "RosMapping":
        names = [t.topic for t in self.topics]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"topics {twice} are listed more than once; list each topic once with all its channels")
        return self


def load_mapping(path: str | Path) -> RosMapping:
    return load_mapping_file(path, RosMapping)
