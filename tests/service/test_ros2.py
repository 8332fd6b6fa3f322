"""The ROS 2 node (docs/ros2.md): the whole loop on one machine with real rclpy publishers and
subscribers over Fast DDS, a real `kneecast serve` process, `kneecast ros2-replay` in its own process,
and the node's notices for inputs it cannot use."""

from __future__ import annotations

import asyncio
import json
import secrets
import threading
import time

import pytest

rclpy = pytest.importorskip("rclpy")

from kneecast.cli import main  # noqa: E402
from kneecast.loadtest.server_process import ServerProcess  # noqa: E402
from kneecast.ros2.bench import bench  # noqa: E402
from kneecast.ros2.mapping import FLOAT_ARRAY, IMU, JOINT_STATE  # noqa: E402
from kneecast.ros2.node import RosBridge  # noqa: E402
from kneecast.ros2.replay import published_topics, replay_mapping  # noqa: E402
from tests.common import REPO  # noqa: E402


def test_a_recording_becomes_the_topics_labs_publish():
    name, topics = published_topics("synthetic", prefix="/r", seconds=2.0)
    kinds = {t.topic: (t.type, t.rate_hz, len(t.channels)) for t in topics}
    assert kinds == {"/r/emg": (FLOAT_ARRAY, 1000.0, 11), "/r/joint_states": (JOINT_STATE, 1000.0, 5),
                     **{f"/r/{where}/imu": (IMU, 200.0, 6) for where in ("foot", "shank", "thigh", "trunk")}}  # fmt: skip
    thigh = next(t for t in topics if t.topic == "/r/thigh/imu")
    assert thigh.fields[0] == "linear_acceleration.x" and thigh.scales[0] == pytest.approx(1 / 9.80665)  # m/s^2 back to g
    mapping = replay_mapping(topics, "focalgatednet")
    mapping.check_model([c["name"] for c in json.loads((REPO / "models/focalgatednet/1/manifest.json").read_text())["channels"]], "replay")


def test_the_loop_replay_node_service_subscriber_matches_the_websocket_path():
    figures = bench("synthetic", seconds=8.0)
    assert figures["errors"] == {} and figures["notices"] == []
    assert figures["names_are_horizons"] and figures["forecast_names"] == ["knee_t+20ms", "knee_t+60ms", "knee_t+100ms"]
    # every forecast the node published reached the subscriber; the rest of the stride's rate went as stale windows
    assert figures["forecasts_received"] == figures["forecasts_published"]
    assert figures["forecasts_received"] + figures["windows_replaced_as_stale"] >= 0.95 * (figures["frames_sent"] - 128) / 10
    assert figures["forecast_rate_hz"] > 0.6 * figures["stride_rate_hz"]
    assert figures["clean_forecasts"] >= 0.5 * figures["forecasts_received"]
    events = [(e.get("stream", e.get("type")), e.get("action"), e.get("seq"), e.get("frames")) for e in figures["events"]]
    assert figures["max_forecast_difference_clean_deg"] < 1e-3, (figures["max_frame_difference"], events[:20])
    for topic, late in figures["placed_late_ms"].items():  # causal: no sample placed before the replay's time for it
        assert late["min"] >= 0 and (late["headerless"] or late["max"] == 0), (topic, late)
    assert figures["node_latency_ms"]["n"] == figures["forecasts_received"] and figures["node_latency_ms"]["p99"] > 0


def publish_for(node, publishers: list, seconds: float) -> None:
    """The wrong inputs: an Imu where the mapping expects a Float32MultiArray, joint states without the knee."""
    from sensor_msgs.msg import Imu, JointState

    wrong_type, no_knee = publishers
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        wrong_type.publish(Imu())
        no_knee.publish(JointState(name=["hip_sagittal"], position=[0.1]))
        time.sleep(0.01)


def test_a_silent_topic_a_missing_field_and_a_wrong_type_each_get_a_notice_and_the_node_keeps_running():
    from sensor_msgs.msg import Imu, JointState

    prefix = f"/kneecast_bad_{secrets.token_hex(3)}"
    _, topics = published_topics("synthetic", prefix=prefix, seconds=1.0)
    mapping = replay_mapping(topics, "focalgatednet", forecast_topic=f"{prefix}/forecast")
    emg, joints = mapping.topics[0], mapping.topics[1]
    emg.topic, joints.topic = f"{prefix}/wrong_type", f"{prefix}/no_knee"  # the IMU topics: nobody publishes
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("kneecast_bad_inputs", context=context)
    publishers = [node.create_publisher(Imu, emg.topic, 10), node.create_publisher(JointState, joints.topic, 10)]
    feeder = threading.Thread(target=publish_for, args=(node, publishers, 5.0), daemon=True)
    feeder.start()
    try:
        with ServerProcess(["--model-repository", str(REPO / "models")]) as server:
            bridge = RosBridge(mapping, server.ws_url, where="test mapping", node_name="kneecast_bad", topic_timeout_s=2.0)
            stats = asyncio.run(bridge.run(duration_s=4.5))
    finally:
        feeder.join()
        node.destroy_node()
        context.try_shutdown()
    notices = "\n".join(stats.notices)
    assert f"{emg.topic}: no message in 2 s: it is published as sensor_msgs/msg/Imu, and the mapping reads it as std_msgs/msg/Float32MultiArray" in notices
    assert f"{joints.topic}: message skipped: {joints.topic}: no position of joint 'ankle_sagittal' in the message (joints ['hip_sagittal'])" in notices
    assert f"{prefix}/foot/imu: no message in 2 s: nothing publishes it; no frame goes out until it publishes" in notices
    assert stats.frames_sent == 0 and stats.errors == {}  # it waited for its inputs, and the session stayed open


def test_the_node_refuses_a_bad_mapping_file_before_touching_ros(tmp_path, capsys):
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps({"topics": [{"topic": "/emg", "type": "std_msgs/msg/Float32MultiArray", "rate_hz": 1000,
                                            "channels": [{"field": "data[x]", "channel": "gastrocmed"}]}]}))  # fmt: skip
    with pytest.raises(SystemExit, match=r"kneecast ros2: .*mapping.json: topics\[0\]: channels\[0\].field: 'data\[x\]' is not a field"):
        main(["ros2", str(path), "--url", "ws://127.0.0.1:9/v1/stream"])

