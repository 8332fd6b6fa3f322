"""`kneecast ros2`: ROS 2 topics in, aligned onto the model's clock, streamed to /v1/stream, forecasts
out as `sensor_msgs/msg/JointState` (docs/ros2.md).

rclpy spins its executor in a thread of its own; each subscription callback only reads the mapped
fields and queues (topic, stamp, values). One asyncio loop drains the queue every `poll_s`, places
each sample on one clock, pushes it into the aligner (kneecast.gait.alignment, as the LSL bridge does)
and sends the frames it releases.

The clock: ROS time in integer nanoseconds, less an origin (a whole second before the first sample),
so that a sample stamped on a model tick is exactly on it. A stamped message (Imu, JointState) is at
its `header.stamp`. A `Float32MultiArray` has no header: its samples are timed by count at the
topic's `rate_hz`, starting at the model tick at or after the earliest arrival of its first
messages (less their count's time), so delivery jitter never moves a sample. A sample cannot have
been taken after it arrived, so placed so it is never earlier than it was taken (causal), at the cost
of up to one tick; a message lost on the way shifts the rest by one period, and the count keeps its
device's clock, not the stamped topics'.

Each forecast goes out with `header.stamp` = the time of the last input frame it was computed from,
one joint name per horizon (`knee_t+20ms`) and the knee angle in radians.
"""

from __future__ import annotations

import asyncio
import collections
import gc
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from kneecast.clients.bridge import BridgeStats, ForwardingSession, StopRule
from kneecast.clients.stream import Prediction, StreamClient
from kneecast.gait.alignment import Aligner, StreamSpec

from .mapping import FLOAT_ARRAY, IMU, MissingValue, RosMapping, TopicMap

log = logging.getLogger("kneecast.ros2")
NS = 1_000_000_000
ORIGIN_MARGIN_S = 10  # the clock's origin is this many whole seconds before the first sample
CALIBRATION_S = 0.2  # a headerless topic's timing is fixed from its messages in its first 200 ms
WATCH_EVERY_S = 1.0
# The default alignment lookahead: rclpy's executor, sharing the GIL with the session's loop, hands
# over topics in bursts (one topic's backlog, then the next's), and on 2 busy cores `ros2-bench` saw
# one topic up to ~15 ms behind another; a lookahead shorter than that holds on-time streams.
DEFAULT_MAX_WAIT_MS = 20.0


def message_class(message_type: str):
    if message_type == FLOAT_ARRAY:
        from std_msgs.msg import Float32MultiArray

        return Float32MultiArray
    if message_type == IMU:
        from sensor_msgs.msg import Imu

        return Imu
    from sensor_msgs.msg import JointState

    return JointState


def horizon_names(horizons_ms: list[float]) -> list[str]:
    return [f"knee_t+{h:g}ms" for h in horizons_ms]


@dataclass
class Sample:
    """One message's mapped values as the callback saw it: stamp_ns is None for a headerless message."""

    topic: int
    stamp_ns: int | None
    arrival_ns: int  # ROS clock at the callback
    arrival_perf: float  # time.perf_counter() at the callback, for the latency figures
    values: np.ndarray | None  # None: the message lacked a mapped field (`problem` says which)
    problem: str = ""


class RosEndpoint:
    """The rclpy side: one context, one node, a subscription per mapped topic, the forecast publisher,
    and an executor thread. Callbacks append to `inbox` (a deque: appends and pops are thread-safe)."""

    def __init__(self, mapping: RosMapping, node_name: str):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(node_name, context=self.context)
        self.inbox: collections.deque[Sample] = collections.deque()
        self.received = [0] * len(mapping.topics)
        for k, topic in enumerate(mapping.topics):
            reliability = ReliabilityPolicy.RELIABLE if topic.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=reliability)
            self.node.create_subscription(message_class(topic.type), topic.topic, self.callback(k, topic), qos)
        self.publisher = self.node.create_publisher(JointState, mapping.forecast_topic, 100)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, name="kneecast-ros2-executor", daemon=True)

    def callback(self, k: int, topic: TopicMap):
        extract, clock, stamped = topic.extractor(), self.node.get_clock(), not topic.headerless

        def on_message(msg) -> None:
            arrival_ns, perf = clock.now().nanoseconds, time.perf_counter()
            self.received[k] += 1
            stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec if stamped else None
            try:
                self.inbox.append(Sample(k, stamp, arrival_ns, perf, extract(msg)))
            except MissingValue as problem:
                self.inbox.append(Sample(k, stamp, arrival_ns, perf, None, str(problem)))

        return on_message

    def publisher_types(self, topic: str) -> list[str]:
        """The message types the topic's publishers declare (the graph's topic types include our subscription's)."""
        return sorted({info.topic_type for info in self.node.get_publishers_info_by_topic(topic)})

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        self.thread.join(2.0)


class TopicClock:
    """Places one topic's samples on the bridge's clock (ns since the origin)."""

    def __init__(self, topic: TopicMap, model_rate_hz: float):
        self.topic, self.model_rate_hz = topic, model_rate_hz
        self.period_ns = NS / topic.rate_hz
        self.count = 0
        self.start_ns: float | None = None  # headerless: time of sample 0
        self.pending: list[Sample] = []  # headerless samples waiting for the start to be fixed
        self.calibration = max(1, int(round(CALIBRATION_S * topic.rate_hz)))

    def place(self, sample: Sample, origin_ns: int) -> list[tuple[float, np.ndarray]]:
        """(seconds on the bridge's clock, values) of the samples this one releases."""
        if not self.topic.headerless:
            return [((sample.stamp_ns - origin_ns) / NS, sample.values)]
        sample.stamp_ns = self.count  # a headerless sample's count, until its time is known
        self.count += 1
        if self.start_ns is None:
            self.pending.append(sample)
            if len(self.pending) < self.calibration:
                return []
            earliest = min(s.arrival_ns - s.stamp_ns * self.period_ns for s in self.pending) - origin_ns
            tick_ns = NS / self.model_rate_hz
            self.start_ns = math.ceil(earliest / tick_ns - 1e-9) * tick_ns  # never before it was taken: causal
            released, self.pending = self.pending, []
            return [(self.time_ns(s.stamp_ns) / NS, s.values) for s in released]
        return [(self.time_ns(sample.stamp_ns) / NS, sample.values)]

    def time_ns(self, count: int) -> float:
        return float(round(self.start_ns + count * self.period_ns))


class RosBridge(ForwardingSession):
    def __init__(self, mapping: RosMapping, url: str, *, where: str = "mapping", stride: int = 10,
                 horizons_ms: list[float] | None = None, token: str | None = None, node_name: str = "kneecast",
                 max_wait_ms: float = DEFAULT_MAX_WAIT_MS, max_hold_ms: float = 1000.0, topic_timeout_s: float = 5.0,
                 poll_s: float = 0.001, record: bool = False):
        super().__init__(record)
        self.mapping, self.url, self.where = mapping, url, where
        self.stride, self.horizons_ms, self.token, self.node_name = stride, horizons_ms, token, node_name
        self.max_wait_ms, self.max_hold_ms, self.topic_timeout_s, self.poll_s = max_wait_ms, max_hold_ms, topic_timeout_s, poll_s
        self.origin_ns: int | None = None

    async def run(self, duration_s: float | None = None, idle_stop_s: float | None = None,
                  started: asyncio.Event | None = None) -> BridgeStats:
        """Bridge until duration_s after the start, or until no message came for idle_stop_s (after the first)."""
        self.mapping.check_served(self.url, self.where, self.token)
        specs = [StreamSpec(t.topic, t.rate_hz, len(t.channels)) for t in self.mapping.topics]
        async with StreamClient(self.url, token=self.token) as client:
            ready = await client.start(self.mapping.channels, stride=self.stride, horizons_ms=self.horizons_ms,
                                       encoding="binary", model=self.mapping.model, version=self.mapping.version)  # fmt: skip
            rate = ready.sample_rate_hz
            aligner = Aligner(specs, rate, max(self.max_wait_ms / 1000, max(s.period_s for s in specs)), self.max_hold_ms / 1000)
            self.stats = BridgeStats(channels=list(ready.channels), specs=specs, sample_rate_hz=rate, seq_len=ready.seq_len,
                                     horizons_ms=list(ready.horizons_ms), model=ready.model,
                                     pulled=[[] for _ in specs])  # fmt: skip
            clocks = [TopicClock(t, rate) for t in self.mapping.topics]
            gc.freeze()  # what start-up made stays out of the collector: a full collection of it stalled delivery ~80 ms
            # Subscribed only now, with the session ready and the executor spinning at once: messages that
            # queued while a server warmed up would come in a burst, late, and skew a headerless topic's timing.
            endpoint = RosEndpoint(self.mapping, self.node_name)
            endpoint.thread.start()
            log.info("bridging %s -> %s (model %s v%s), forecasts on %s", [s.name for s in specs], self.url,
                     ready.model, ready.version, self.mapping.forecast_topic)  # fmt: skip
            receiver = asyncio.create_task(self.receive(client, self.publisher(endpoint, ready.horizons_ms, rate)))
            watcher = asyncio.create_task(self.watch(endpoint))
            if started is not None:
                started.set()
            try:
                await self.pump(client, endpoint, clocks, aligner, ready.limits.max_frames_per_message, duration_s, idle_stop_s)
                await asyncio.sleep(0.5)  # the last forecasts
            finally:
                watcher.cancel()
                receiver.cancel()
                endpoint.close()
        return self.stats

    def publisher(self, endpoint: RosEndpoint, horizons_ms: list[float], rate: float):
        from sensor_msgs.msg import JointState

        names, tick_ns = horizon_names(horizons_ms), NS / rate

        def publish(message: Prediction) -> float:
            msg = JointState()
            stamp = self.origin_ns + int(round(message.seq * tick_ns))
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, NS)
            msg.header.frame_id = self.mapping.frame_id
            msg.name = names
            msg.position = [math.radians(v) for v in message.knee_angle_deg]
            endpoint.publisher.publish(msg)
            return time.perf_counter()

        return publish

    async def pump(self, client: StreamClient, endpoint: RosEndpoint, clocks: list[TopicClock], aligner: Aligner,
                   max_frames: int, duration_s: float | None, idle_stop_s: float | None) -> None:
        """Drain, place, align, send: the bridge's one loop."""
        stop, newest = StopRule(duration_s, idle_stop_s), -np.inf
        while not stop.reached():
            batches: dict[int, list[tuple[float, np.ndarray]]] = {}
            while endpoint.inbox:
                sample = endpoint.inbox.popleft()
                if sample.values is None:
                    self.notice(f"{self.mapping.topics[sample.topic].topic}: message skipped: {sample.problem}")
                    continue
                if self.origin_ns is None:
                    self.origin_ns = ((sample.stamp_ns or sample.arrival_ns) // NS - ORIGIN_MARGIN_S) * NS
                if sample.stamp_ns is not None and sample.stamp_ns < self.origin_ns:
                    self.notice(f"{self.mapping.topics[sample.topic].topic}: message stamped {ORIGIN_MARGIN_S} s or more "
                                "before the first one skipped (is its clock another machine's?)")  # fmt: skip
                    continue
                batches.setdefault(sample.topic, []).extend(clocks[sample.topic].place(sample, self.origin_ns))
                newest = max(newest, sample.arrival_perf)
                stop.data()
            for k, placed in batches.items():
                if not placed:
                    continue
                times = np.array([t for t, _ in placed])
                values = np.stack([v for _, v in placed])
                self.note(aligner.push(k, times, values))
                if self.record:
                    self.stats.pulled[k].append((times, values))
            await self.send(client, aligner.advance(), max_frames, newest)
            await asyncio.sleep(self.poll_s)

    async def watch(self, endpoint: RosEndpoint) -> None:
        """A notice for each mapped topic that has not published within topic_timeout_s, saying what the
        ROS graph shows for it (no publisher, or one of another type); the bridge keeps waiting for it."""
        begin = time.monotonic()
        while True:
            await asyncio.sleep(WATCH_EVERY_S)
            if time.monotonic() - begin < self.topic_timeout_s:
                continue
            for k, topic in enumerate(self.mapping.topics):
                if endpoint.received[k]:
                    continue
                types = endpoint.publisher_types(topic.topic)
                if not types:
                    why = "nothing publishes it"
                elif topic.type not in types:
                    why = f"it is published as {', '.join(types)}, and the mapping reads it as {topic.type}"
                elif topic.reliability == "reliable":
                    why = f"it has a {topic.type} publisher, which may be best-effort: a reliable subscription hears none (set \"reliability\": \"best_effort\")"
                else:
                    why = f"it has a {topic.type} publisher, yet nothing arrived"
                self.notice(f"{topic.topic}: no message in {self.topic_timeout_s:g} s: {why}; no frame goes out until it publishes")
