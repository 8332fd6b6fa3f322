"""`kneecast ros2-bench`: the ROS 2 loop on one machine, and the issue's goals measured (docs/ros2.md "Goals").

    ros2-replay (its own process) -> topics -> kneecast ros2 (here) -> service (its own process)
        -> forecast topic -> a subscriber (here)

Figures:
- forecasts received by the subscriber, and their rate against the stride's;
- the WebSocket path: the samples the node received, at the times it placed them, held offline onto the
  model's ticks and streamed to the same server as one plain session from the node's first frame,
  paced a stride at a time; the largest difference between
  its forecasts and the subscriber's at the same frames (over all, and over those whose window and
  horizons touch no hold run: a topic the node held differs by design), and between the frames;
- where each topic's samples were placed against the times the replay gave them (stamped: exactly;
  headerless: up to a tick late, never early);
- the node's latency beyond the service's own (newest message in -> forecast published, less the
  service's `latency_ms.total`), and sensor time -> forecast at the subscriber (ROS clock).
"""

from __future__ import annotations

import asyncio
import re
import secrets
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from kneecast.gait.alignment import align_offline
from kneecast.lsl.bench import clean_forecasts
from kneecast.lsl.bench import received as pulled_samples

from .mapping import RADIANS_FIELDS, load_mapping
from .node import NS, RosBridge, horizon_names
from .replay import published_topics

REPO_MODELS = Path(__file__).resolve().parent.parent / "models"
T0_LINE = re.compile(r"from ROS time (\d+) ns")


class ForecastListener:
    """A subscriber to the forecast topic in a context of its own: (stamp ns, degrees per horizon, arrival ns)."""

    def __init__(self, topic: str):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import JointState

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("kneecast_bench_listener", context=self.context)
        self.received: list[tuple[int, np.ndarray, int, list[str]]] = []
        clock = self.node.get_clock()

        def on_forecast(msg) -> None:
            stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
            self.received.append((stamp, np.degrees(np.asarray(msg.position)), clock.now().nanoseconds, list(msg.name)))

        self.node.create_subscription(JointState, topic, on_forecast, 100)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def stop(self) -> list:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        return self.received


def reference_streams(topics, mapping, t0_ns: int, origin_ns: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each topic's samples at the times the replay stamped them (headerless ones included), in the model's
    units as the node computes them, on the node's clock."""
    by_topic = {t.topic: t for t in topics}
    streams = []
    for topic_map in mapping.topics:
        topic = by_topic[topic_map.topic]
        degrees = np.array([180 / np.pi if f.split("[")[0] in RADIANS_FIELDS and topic.type.endswith("JointState") else 1.0
                            for f in topic.fields])  # fmt: skip
        streams.append(((t0_ns - origin_ns) / NS + topic.times, topic.values * degrees * np.array(topic.scales)))
    return streams


async def websocket_forecasts(url: str, channels: list[str], frames: np.ndarray, first_seq: int, stride: int,
                              horizons_ms: list[float], model: str | None, wanted: set[int]) -> dict[int, np.ndarray]:
    """The frames streamed as one plain session, a stride at a time, each chunk's forecast awaited when
    the node had one there (so the server never drops a window as stale); {seq: degrees per horizon}."""
    from kneecast.clients.stream import Prediction, StreamClient

    got: dict[int, np.ndarray] = {}
    async with StreamClient(url) as client:
        await client.start(channels, stride=stride, horizons_ms=horizons_ms, encoding="binary", model=model)
        for start in range(0, len(frames), stride):
            chunk = frames[start : start + stride]
            await client.send_frames(chunk, seq=first_seq + start)
            expect = [s for s in range(first_seq + start, first_seq + start + len(chunk)) if s in wanted]
            while expect and max(got, default=-1) < expect[-1]:
                try:
                    message = await client.recv(timeout=2.0)
                except TimeoutError:  # not a forecast position of a contiguous session (the node's restarted after a reset)
                    break
                if isinstance(message, Prediction):
                    got[message.seq] = np.asarray(message.knee_angle_deg)
    return got


def placement_ms(topic, placed_s: np.ndarray, true_s: np.ndarray) -> dict:
    """Placed minus true time of a topic's samples (the node's first n; the replay's are all of them)."""
    late = (placed_s - true_s[: len(placed_s)]) * 1e3
    return {"min": round(float(late.min()), 3) + 0.0, "max": round(float(late.max()), 3) + 0.0, "headerless": topic.headerless}  # + 0.0: no -0


def percentiles(values) -> dict:
    values = np.asarray(values, float)
    return {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99)), "n": int(len(values))}


def bench(recording: str = "synthetic", seconds: float = 20.0, model: str | None = None, stride: int = 10,
          model_repository: Path = REPO_MODELS, seed: int = 0, fmt: str | None = None) -> dict:
    """Run the loop once and measure every goal; returns the figures (docs/ros2.md)."""
    import os

    from kneecast.loadtest.server_process import CpuMeter, ServerProcess

    prefix = f"/kneecast_bench_{secrets.token_hex(3)}"
    serve_args = ["--model-repository", str(model_repository), *(["--model", model] if model else [])]
    options = [*(["--format", fmt] if fmt else []), *(["--model", model] if model else []), "--seed", str(seed)]
    with ServerProcess(serve_args) as server, tempfile.TemporaryDirectory() as scratch:
        mapping_path = Path(scratch) / "mapping.json"
        replay = subprocess.Popen([sys.executable, "-m", "kneecast", "ros2-replay", recording, "--prefix", prefix,
                                   "--seconds", f"{seconds:g}", "--write-mapping", str(mapping_path),
                                   "--wait-subscribers", "30", *options],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
        output = []
        for line in replay.stdout:
            output.append(line)
            if line.startswith("wrote "):
                break
        else:
            raise RuntimeError(f"ros2-replay ended before writing its mapping:\n{''.join(output)}")
        mapping = load_mapping(mapping_path)
        mapping.forecast_topic = f"{prefix}/forecast"
        listener = ForecastListener(mapping.forecast_topic)
        bridge = RosBridge(mapping, server.ws_url, where="replay mapping", stride=stride, node_name="kneecast_bench", record=True)
        meters = {"server": CpuMeter(server.pid), "replay": CpuMeter(replay.pid), "node_and_subscriber": CpuMeter(os.getpid())}
        for meter in meters.values():
            meter.start()
        try:
            stats = asyncio.run(bridge.run(duration_s=seconds + 40.0, idle_stop_s=1.0))
            cpu = {name: meter.stop()["cores_used"] for name, meter in meters.items()}
        finally:
            received = listener.stop()
            if replay.poll() is None:
                replay.terminate()
            output += replay.stdout.read().splitlines(keepends=True)
            replay.wait(10)
        started = [T0_LINE.search(line) for line in output]
        t0_ns = int(next(m for m in started if m).group(1))
        if not stats.sent or not received:
            raise RuntimeError(f"the loop produced no forecast (frames sent {stats.frames_sent}, notices {stats.notices}, "
                               f"errors {stats.errors})")  # fmt: skip
        rate, first = stats.sample_rate_hz, stats.sent[0][0]
        sent = np.concatenate([f for _, f in stats.sent])
        _, topics = published_topics(recording, prefix=prefix, seconds=seconds, seed=seed, fmt=fmt)
        truth = reference_streams(topics, mapping, t0_ns, bridge.origin_ns)
        placed = pulled_samples(stats)  # every sample as the node placed it on its clock
        reference = align_offline(placed, stats.specs, rate, first, len(sent))
        seqs = np.array([int(round((stamp - bridge.origin_ns) * rate / NS)) for stamp, *_ in received])
        ws = asyncio.run(websocket_forecasts(server.ws_url, stats.channels, reference, first, stride, stats.horizons_ms,
                                             mapping.model, set(seqs.tolist())))  # fmt: skip
    through = np.stack([values for _, values, *_ in received])
    common = np.array([i for i, s in enumerate(seqs) if s in ws], int)
    difference = np.abs(through[common] - np.stack([ws[seqs[i]] for i in common])).max(axis=1) if len(common) else np.zeros(0)
    clean = clean_forecasts(stats, seqs[common]) if len(common) else np.zeros(0, bool)
    span_s = (received[-1][0] - received[0][0]) / NS
    return {
        "recording": recording, "seconds": float(max(t.times[-1] for t in topics)), "model": stats.model, "stride": stride,
        "topics": {t.topic: {"type": t.type, "rate_hz": t.rate_hz, "channels": len(t.channels)} for t in topics},
        "forecast_topic": mapping.forecast_topic, "forecast_names": received[0][3],
        "names_are_horizons": received[0][3] == horizon_names(stats.horizons_ms),
        "frames_sent": stats.frames_sent, "forecasts_published": stats.forecasts, "forecasts_received": len(received),
        "forecast_rate_hz": (len(received) - 1) / span_s if span_s > 0 else 0.0, "stride_rate_hz": rate / stride,
        "windows_replaced_as_stale": stats.stale_replaced, "cores_used": cpu,
        "events": [e if isinstance(e, dict) else e.__dict__ for e in stats.events], "notices": stats.notices,
        "errors": stats.errors,
        "max_frame_difference": float(np.abs(sent - reference).max()),
        # how far each topic's samples were placed from the times the replay gave them (a headerless one
        # is placed on the tick at or after its earliest arrival: later, never earlier)
        "placed_late_ms": {t.topic: placement_ms(t, times, truth[k][0]) for k, (t, (times, _)) in enumerate(zip(mapping.topics, placed))},
        "compared_forecasts": len(common),
        "max_forecast_difference_deg": float(difference.max()) if len(common) else None,
        "clean_forecasts": int(clean.sum()),  # windows and horizons clear of any hold run (lsl.bench.clean_forecasts)
        "max_forecast_difference_clean_deg": float(difference[clean].max()) if clean.any() else None,
        "node_latency_ms": percentiles(stats.bridge_latency_ms),
        "service_total_ms": percentiles(stats.service_total_ms),
        "end_to_end_ms": percentiles([(arrival - stamp) / 1e6 for stamp, _, arrival, _ in received]),
    }  # fmt: skip
