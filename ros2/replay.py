"""`kneecast ros2-replay`: a recording published on ROS 2 topics at its sensors' native rates, in real
time, for a one-machine loop with `kneecast ros2` (docs/ros2.md).

The recording is read as `kneecast lsl-replay` reads it (kneecast.lsl.replay.load_published: one
stream per sensor group at its native rate). Each group becomes topics of the types labs publish:
- goniometers: one `sensor_msgs/msg/JointState` topic, a joint per channel, in radians;
- IMUs whose channels read LOCATION_Accel_X .. LOCATION_Gyro_Z: a `sensor_msgs/msg/Imu` topic per
  location, acceleration in m/s^2 (kneecast's are in g), angular velocity in rad/s;
- anything else (EMG): one `std_msgs/msg/Float32MultiArray` topic, a value per channel, as recorded.
Each sample is one message; stamped messages carry the replay's start time plus the sample's time in
the recording, the start being a whole millisecond of ROS time.
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass

import numpy as np

from .mapping import FLOAT_ARRAY, IMU, JOINT_STATE, RosMapping, TopicChannel, TopicMap
from .node import NS, message_class

STANDARD_GRAVITY = 9.80665  # m/s^2 per g
IMU_CHANNEL = re.compile(r"(.+)_(Accel|Gyro)_([XYZ])$")
IMU_VECTORS = {"Accel": "linear_acceleration", "Gyro": "angular_velocity"}


@dataclass
class PublishedTopic:
    """One topic as published: sample times in seconds from the replay's start, values in ROS units,
    and for each value the mapping's field, the model channel and the scale back to its unit."""

    topic: str
    type: str
    rate_hz: float
    times: np.ndarray  # [n]
    values: np.ndarray  # [n, c] float64
    fields: list[str]
    channels: list[str]
    scales: list[float]

    def map(self) -> TopicMap:
        return TopicMap(topic=self.topic, type=self.type, rate_hz=self.rate_hz, reliability="reliable",
                        channels=[TopicChannel(field=f, channel=c, scale=s) for f, c, s in zip(self.fields, self.channels, self.scales)])  # fmt: skip


def ros_name(text: str) -> str:
    return re.sub(r"[^a-z0-9_]", "_", text.lower())


def published_topics(recording: str, *, prefix: str = "/kneecast_replay", seconds: float | None = None, seed: int = 0,
                     trial: str | None = None, fmt: str | None = None) -> tuple[str, list[PublishedTopic]]:
    """(the recording's name, its topics): RECORDING as `kneecast lsl-replay` takes it."""
    from kneecast.lsl.replay import load_published

    loaded = load_published(recording, seconds=seconds, seed=seed, trial=trial, fmt=fmt)
    topics = []
    for stream in loaded.streams:
        times, values, group = stream.times, np.asarray(stream.values, np.float64), ros_name(stream.name.rsplit("-", 1)[-1])
        imu = [IMU_CHANNEL.match(c) for c in stream.channels]
        if stream.type == "Goniometer":
            topics.append(PublishedTopic(f"{prefix}/joint_states", JOINT_STATE, stream.rate_hz, times, np.radians(values),
                                         [f"position[{c}]" for c in stream.channels], list(stream.channels),
                                         [1.0] * len(stream.channels)))  # fmt: skip
        elif stream.type == "IMU" and all(imu):
            for location in dict.fromkeys(m.group(1) for m in imu):
                columns = [i for i, m in enumerate(imu) if m.group(1) == location]
                gains = np.array([STANDARD_GRAVITY if imu[i].group(2) == "Accel" else 1.0 for i in columns])
                topics.append(PublishedTopic(f"{prefix}/{ros_name(location)}/imu", IMU, stream.rate_hz, times,
                                             values[:, columns] * gains,
                                             [f"{IMU_VECTORS[imu[i].group(2)]}.{imu[i].group(3).lower()}" for i in columns],
                                             [stream.channels[i] for i in columns], (1.0 / gains).tolist()))  # fmt: skip
        else:
            topics.append(PublishedTopic(f"{prefix}/{group}", FLOAT_ARRAY, stream.rate_hz, times, values,
                                         [f"data[{i}]" for i in range(len(stream.channels))], list(stream.channels),
                                         [1.0] * len(stream.channels)))  # fmt: skip
    return loaded.name, topics


def replay_mapping(topics: list[PublishedTopic], model: str | None = None, forecast_topic: str = "/kneecast/forecast") -> RosMapping:
    """The mapping `kneecast ros2` needs for these topics."""
    return RosMapping(model=model, topics=[t.map() for t in topics], forecast_topic=forecast_topic)


class TopicPublisher:
    """The topics, published in real time from a thread: `start()`, `wait()`, `stop()`."""

    def __init__(self, topics: list[PublishedTopic], node_name: str = "kneecast_replay", tick_s: float = 0.0005):
        import rclpy
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.topics, self.tick_s = topics, tick_s
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.publishers = [self.node.create_publisher(message_class(t.type), t.topic, qos) for t in topics]
        self.t0_ns: int | None = None
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._run, name="kneecast-ros2-replay", daemon=True)

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Until every topic has a subscriber (messages before that are lost to a late one); False on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() for p in self.publishers):
                return True
            time.sleep(0.05)
        return False

    def start(self) -> int:
        """Begin publishing 50 ms from now, at a whole millisecond of ROS time; returns that time in ns."""
        now = self.node.get_clock().now().nanoseconds
        self.t0_ns = -(-(now + 50_000_000) // 1_000_000) * 1_000_000
        self.thread.start()
        return self.t0_ns

    def message(self, topic: PublishedTopic, i: int):
        msg = message_class(topic.type)()
        row = topic.values[i]
        if topic.type == FLOAT_ARRAY:
            msg.data = row.astype(np.float32).tolist()
            return msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(self.t0_ns + int(round(topic.times[i] * NS)), NS)
        if topic.type == JOINT_STATE:
            msg.name = [f[len("position["):-1] for f in topic.fields]
            msg.position = row.tolist()
        else:
            for field, value in zip(topic.fields, row):
                vector, axis = field.split(".")
                setattr(getattr(msg, vector), axis, float(value))
        return msg

    def _run(self) -> None:
        sent, clock = [0] * len(self.topics), self.node.get_clock()
        while not self.stopping.is_set():
            now_s = (clock.now().nanoseconds - self.t0_ns) / NS
            for k, (topic, publisher) in enumerate(zip(self.topics, self.publishers)):
                due = int(np.searchsorted(topic.times, now_s, side="right"))
                for i in range(sent[k], due):
                    publisher.publish(self.message(topic, i))
                sent[k] = max(sent[k], due)
            if all(n == len(t.times) for n, t in zip(sent, self.topics)):
                return
            time.sleep(self.tick_s)

    @property
    def duration_s(self) -> float:
        return max(float(t.times[-1]) for t in self.topics)

    def wait(self, timeout: float | None = None) -> None:
        self.thread.join(timeout)

    def stop(self) -> None:
        self.stopping.set()
        if self.thread.is_alive():
            self.thread.join(5.0)
        self.node.destroy_node()
        self.context.try_shutdown()

