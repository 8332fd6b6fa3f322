"""The ROS 2 node's mapping file (ros2/mapping.py, docs/ros2.md "Mapping file"): fields checked against
their message type at load, values read from real message objects when rclpy's messages are installed."""

from __future__ import annotations

import json
import math

import pytest

from kneecast.clients.bridge import MappingError
from kneecast.ros2.mapping import MissingValue, load_mapping

GOOD = {"model": "focalgatednet", "topics": [
    {"topic": "/emg", "type": "std_msgs/Float32MultiArray", "rate_hz": 1000,
     "channels": [{"field": "data[2]", "channel": "gastrocmed", "scale": 1000}]},
    {"topic": "/thigh/imu", "type": "sensor_msgs/msg/Imu", "rate_hz": 200,
     "channels": [{"field": "angular_velocity.z", "channel": "thigh_Gyro_Z"}]},
    {"topic": "/joint_states", "type": "sensor_msgs/msg/JointState", "rate_hz": 1000,
     "channels": [{"field": "position[knee]", "channel": "knee_sagittal", "knee_sign": -1}]}]}


def write(tmp_path, mapping) -> str:
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps(mapping))
    return str(path)


@pytest.mark.parametrize("change, where, says", [
    (lambda m: m["topics"][1]["channels"][0].update(field="angular_vel.z"), "topics[1]",
     "channels[0].field: 'angular_vel.z' is not a field of sensor_msgs/msg/Imu"),
    (lambda m: m["topics"][0]["channels"][0].update(field="data"), "topics[0]", "'data' is not a field of std_msgs/msg/Float32MultiArray (it has data[i])"),
    (lambda m: m["topics"][2]["channels"][0].update(field="angle[knee]"), "topics[2]", "position[JOINT]"),
    (lambda m: m["topics"][0].update(type="sensor_msgs/msg/Image"), "topics[0].type", "Input should be"),
    (lambda m: m["topics"][0].pop("rate_hz"), "topics[0].rate_hz", "Field required"),
    (lambda m: m["topics"][0].update(reliability="sometimes"), "topics[0].reliability", "'best_effort' or 'reliable'"),
    (lambda m: m["topics"][1].update(topic="/emg"), "top level", "topics ['/emg'] are listed more than once"),
    (lambda m: m["topics"][1]["channels"][0].update(channel="gastrocmed"), "top level", "['gastrocmed'] are fed by more than one"),
    (lambda m: m["topics"][0]["channels"].append({"field": "data[2]", "channel": "soleus"}), "topics[0]", "fields ['data[2]']"),
])  # fmt: skip
def test_a_bad_mapping_names_the_file_and_the_field(tmp_path, change, where, says):
    mapping = json.loads(json.dumps(GOOD))
    change(mapping)
    path = write(tmp_path, mapping)
    with pytest.raises(MappingError) as error:
        load_mapping(path)
    assert str(error.value).startswith(f"{path}: {where}: ") and says in str(error.value), str(error.value)


def test_fields_are_read_from_real_messages_in_the_models_units(tmp_path):
    pytest.importorskip("rclpy")
    from sensor_msgs.msg import Imu, JointState
    from std_msgs.msg import Float32MultiArray

    mapping = load_mapping(write(tmp_path, GOOD))
    assert mapping.topics[0].type == "std_msgs/msg/Float32MultiArray" and mapping.topics[0].headerless
    emg, imu, joints = (t.extractor() for t in mapping.topics)
    assert emg(Float32MultiArray(data=[0.0, 0.0, 0.5])).tolist() == [500.0]
    with pytest.raises(MissingValue, match=r"/emg: a message of 2 values; the mapping reads data\[2\]"):
        emg(Float32MultiArray(data=[0.0, 0.0]))
    message = Imu()
    message.angular_velocity.z = 1.25
    assert imu(message).tolist() == [1.25]  # rad/s, as the model's gyroscopes
    state = JointState(name=["hip", "knee"], position=[0.1, math.radians(-30.0)])
    assert joints(state).tolist() == pytest.approx([30.0])  # radians -> degrees, then the knee sign
    with pytest.raises(MissingValue, match=r"/joint_states: no position of joint 'knee' in the message \(joints \['hip'\]\)"):
        joints(JointState(name=["hip"], position=[0.1]))
