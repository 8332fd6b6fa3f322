"""The LSL bridge (docs/lsl.md): mapping files, the replay outlets, and the whole loop on loopback with
real liblsl outlets and inlets, a real `kneecast serve` process and the real bridge."""

from __future__ import annotations

import json
import secrets
import struct
import threading
from pathlib import Path

import numpy as np
import pytest
from tests.common import BIOMECHZOO, REPO

pylsl = pytest.importorskip("pylsl")

from kneecast.cli import build_parser, main  # noqa: E402
from kneecast.lsl.bench import bench  # noqa: E402
from kneecast.clients.bridge import MappingError  # noqa: E402
from kneecast.lsl.mapping import load_mapping  # noqa: E402
from kneecast.lsl.replay import load_published  # noqa: E402
from kneecast.service.repository import ModelRepository  # noqa: E402

GOOD = {"model": "focalgatednet", "streams": [{"name": "emg", "channels": [{"index": 0, "channel": "gastrocmed", "scale": 1000}]}]}


@pytest.mark.parametrize("change, where, says", [
    (lambda m: m["streams"][0]["channels"][0].update(index=-1), "streams[0].channels[0].index", "greater than or equal to 0"),
    (lambda m: m["streams"][0].pop("name"), "streams[0]", "at least one of name, type, source_id"),
    (lambda m: m["streams"][0]["channels"][0].update(knee_sign=2), "streams[0].channels[0].knee_sign", "1 or -1"),
    (lambda m: m["streams"][0]["channels"][0].update(scale=0), "streams[0].channels[0]", "non-zero"),
    (lambda m: m["streams"][0].update(interpolation="linear"), "streams[0].interpolation", "only 'hold'"),
    (lambda m: m["streams"][0].update(rate=1000), "streams[0].rate", "Extra inputs"),
    (lambda m: m["streams"].append({"type": "IMU", "channels": [{"index": 3, "channel": "gastrocmed"}]}), "top level", "['gastrocmed']"),
    (lambda m: m["streams"][0]["channels"].append({"index": 0, "channel": "soleus"}), "streams[0]", "indices [0]"),
])  # fmt: skip
def test_a_bad_mapping_file_names_the_file_and_the_field(tmp_path, change, where, says):
    mapping = json.loads(json.dumps(GOOD))
    change(mapping)
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps(mapping))
    with pytest.raises(MappingError) as error:
        load_mapping(path)
    assert str(error.value).startswith(f"{path}: {where}: ") and says in str(error.value), str(error.value)


def test_mapping_against_the_model_and_unreadable_files(tmp_path):
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps(GOOD))
    names = ModelRepository(REPO / "models").load("focalgatednet").channel_names
    with pytest.raises(MappingError, match=r"mapping.json: the model's channels \['tibialisanterior'.* are not mapped"):
        load_mapping(path).check_model(names, str(path))
    path.write_text("{not json")
    with pytest.raises(MappingError, match=r"mapping.json: not JSON"):
        load_mapping(path)
    with pytest.raises(MappingError, match=r"absent.json: cannot read the mapping file"):
        load_mapping(tmp_path / "absent.json")


def test_streams_are_resolved_by_the_mapping_and_checked_against_what_they_carry(tmp_path):
    from kneecast.lsl.bridge import resolve
    from kneecast.lsl.mapping import Mapping

    name = f"kneecast-test-{secrets.token_hex(3)}"
    outlet = pylsl.StreamOutlet(pylsl.StreamInfo(name, "EMG", 2, 1000, "float32", name))  # noqa: F841 (kept open)
    entry = lambda index, **selector: {**selector, "channels": [{"index": index, "channel": "gastrocmed"}]}  # noqa: E731
    with pytest.raises(MappingError, match=rf"m.json: streams\[0\] \(name='{name}-absent'\): no LSL stream found within 0.5 s"):
        resolve(Mapping(streams=[entry(0, name=f"{name}-absent")]), "m.json", timeout_s=0.5)
    with pytest.raises(MappingError, match=r"m.json: streams\[0\].channels\[0\].index: 5, but the stream .* has 2 channels"):
        resolve(Mapping(streams=[entry(5, name=name, type="EMG")]), "m.json", timeout_s=5.0)
    (inlet,) = resolve(Mapping(streams=[entry(1, source_id=name)]), "m.json", timeout_s=5.0)
    assert (inlet.spec.name, inlet.spec.rate_hz, list(inlet.columns)) == (name, 1000.0, [1])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"streams": []}))
    with pytest.raises(SystemExit, match=rf"kneecast lsl: {bad}: streams: List should have at least 1 item"):
        main(["lsl", str(bad)])


def test_lsl_replay_publishes_native_rates_with_their_own_timestamps_and_writes_the_mapping(tmp_path):
    prefix = f"kneecast-test-{secrets.token_hex(3)}"
    mapping_path = tmp_path / "replay.json"
    runner = threading.Thread(target=main, args=(["lsl-replay", "synthetic", "--seconds", "3", "--prefix", prefix,
                                                  "--write-mapping", str(mapping_path)],), daemon=True)  # fmt: skip
    runner.start()
    found = {}
    for group in ("emg", "imu"):
        info = pylsl.resolve_bypred(f"name='{prefix}-{group}'", 1, 10.0)[0]
        inlet = pylsl.StreamInlet(info)
        inlet.open_stream(5.0)
        samples, stamps = [], []
        while len(stamps) < 60:
            chunk, times = inlet.pull_chunk(timeout=1.0)
            samples += chunk
            stamps += times
        found[group] = (info, np.diff(stamps))
    runner.join(10.0)
    emg, imu = found["emg"], found["imu"]
    assert (emg[0].type(), emg[0].nominal_srate(), emg[0].channel_count()) == ("EMG", 1000.0, 11)
    assert (imu[0].type(), imu[0].nominal_srate(), imu[0].channel_count()) == ("IMU", 200.0, 24)
    np.testing.assert_allclose(emg[1], 1e-3, atol=1e-6)  # each sample's own timestamp, not its arrival time
    np.testing.assert_allclose(imu[1], 5e-3, atol=1e-6)
    mapping = load_mapping(mapping_path)
    model = ModelRepository(REPO / "models").load("focalgatednet")
    mapping.check_model(model.channel_names, str(mapping_path))  # the replay's mapping feeds every model channel
    assert [s.name for s in mapping.streams] == [f"{prefix}-emg", f"{prefix}-gon", f"{prefix}-imu"]


def test_the_loop_replay_bridge_service_forecast_outlet_on_loopback():
    """Synthetic recording (EMG, goniometers at 1 kHz, IMU at 200 Hz) through the real loop. The lookahead
    is raised to 300 ms so that a busy machine's scheduling delays do not force holds (docs/lsl.md)."""
    figures = bench("synthetic", seconds=5.0, max_wait_ms=300.0, drift_minutes=0.5)
    assert figures["forecasts_read"] >= 150 and figures["errors"] == {}  # of ~480 windows in 5 s
    assert figures["forecast_timestamps_are_frame_times"]
    assert figures["outlet"]["type"] == "KneeForecast"
    assert figures["outlet"]["channels"] == ["knee_angle_t+20ms", "knee_angle_t+60ms", "knee_angle_t+100ms"]
    assert "t + horizon_ms" in figures["outlet"]["predicted_time"]
    alignment, accuracy = figures["alignment"], figures["accuracy"]
    assert alignment["contiguous"] and alignment["max_abs_outside_holds"] <= 1e-3
    assert accuracy["clean_forecasts"] >= 0.9 * figures["forecasts_read"]
    assert accuracy["max_forecast_difference_clean_deg"] <= 1e-3  # forecast by forecast, equal to the offline model's
    if alignment["held_frames"] == 0:  # every window is clean: the MAE per horizon is the offline evaluation's
        assert accuracy["max_mae_difference_deg"] <= 0.01
    assert figures["drift"]["events"] == 0 and figures["drift"]["contiguous"]
    assert len(figures["bridge_latency_ms"]) == 2 and figures["bridge_latency_ms"]["p99"] >= figures["bridge_latency_ms"]["p50"]


@pytest.mark.skipif(not BIOMECHZOO.is_dir(), reason="the real recordings are not here")
def test_a_c3d_recording_publishes_each_sensor_at_its_native_rate():
    trial = sorted(BIOMECHZOO.glob("Straight_*.c3d"))[2]
    published = load_published(str(trial), prefix="kneecast-test", fmt="biomechzoo")
    rates = {s.type: s.rate_hz for s in published.streams}
    assert rates == {"EMG": 1000.0, "Goniometer": 100.0}  # the Plug-in-Gait knee at its own 100 Hz
    knee = next(s for s in published.streams if s.type == "Goniometer")
    np.testing.assert_allclose(np.diff(knee.times), 0.01, atol=1e-9)


def test_a_camargo_tree_publishes_emg_goniometers_and_imu_at_their_rates(tmp_path):
    from kneecast.gait.synth import write_camargo_tree

    write_camargo_tree(tmp_path, subjects=1, minutes=0.1, seed=1)
    published = load_published(str(tmp_path), prefix="kneecast-test", seconds=4.0)
    assert {s.type: s.rate_hz for s in published.streams} == {"EMG": 1000.0, "Goniometer": 1000.0, "IMU": 200.0}
    imu = next(s for s in published.streams if s.type == "IMU")
    np.testing.assert_allclose(np.diff(imu.times), 0.005, atol=1e-9)
    assert imu.values.shape == (len(imu.times), 24) and imu.times[-1] <= 4.0
    assert published.mapping().channels == [c for s in published.streams for c in s.channels]


def write_xdf(path: Path, streams) -> None:
    """A minimal XDF file as LabRecorder writes one (file header, stream headers, samples, footers)."""
    chunk = lambda tag, body: b"\x04" + struct.pack("<IH", len(body) + 2, tag) + body  # noqa: E731
    out = b"XDF:" + chunk(1, b'<?xml version="1.0"?><info><version>1.0</version></info>')
    for sid, (name, kind, rate, labels, times, values) in enumerate(streams, 1):
        channels = "".join(f"<channel><label>{label}</label><unit>mV</unit></channel>" for label in labels)
        header = (f'<?xml version="1.0"?><info><name>{name}</name><type>{kind}</type><channel_count>{len(labels)}'
                  f"</channel_count><nominal_srate>{rate}</nominal_srate><channel_format>float32</channel_format>"
                  f"<source_id>{name}-1</source_id><desc><channels>{channels}</channels></desc></info>")  # fmt: skip
        out += chunk(2, struct.pack("<I", sid) + header.encode())
        samples = b"".join(b"\x08" + struct.pack("<d", t) + np.asarray(v, "<f4").tobytes() for t, v in zip(times, values))
        out += chunk(3, struct.pack("<I", sid) + b"\x04" + struct.pack("<I", len(times)) + samples)
        footer = (f'<?xml version="1.0"?><info><first_timestamp>{times[0]}</first_timestamp><last_timestamp>{times[-1]}'
                  f"</last_timestamp><sample_count>{len(times)}</sample_count></info>")  # fmt: skip
        out += chunk(6, struct.pack("<I", sid) + footer.encode())
    path.write_bytes(out)


def test_an_xdf_recording_is_published_stream_by_stream(tmp_path):
    rng = np.random.default_rng(0)
    emg_t, gon_t = 5000.0 + np.arange(2000) / 1000, 5000.01 + np.arange(200) / 100
    emg, knee = rng.normal(size=(2000, 2)).astype(np.float32), rng.normal(size=(200, 1)).astype(np.float32)
    path = tmp_path / "session.xdf"
    write_xdf(path, [("Trigno", "EMG", 1000, ["gastrocmed", "soleus"], emg_t, emg),
                     ("Gonio", "Goniometer", 100, ["knee_sagittal"], gon_t, knee)])  # fmt: skip
    published = load_published(str(path), prefix="lab", seconds=1.2005)
    assert [(s.name, s.type, s.rate_hz, s.channels) for s in published.streams] == [
        ("lab-Trigno", "EMG", 1000.0, ["gastrocmed", "soleus"]), ("lab-Gonio", "Goniometer", 100.0, ["knee_sagittal"])]
    emg_stream, gon_stream = published.streams
    np.testing.assert_allclose(emg_stream.times, np.arange(1201) / 1000, atol=1e-9)  # time 0 at the first sample
    np.testing.assert_allclose(gon_stream.times[0], 0.01, atol=1e-9)
    np.testing.assert_array_equal(emg_stream.values, emg[:1201])
    assert published.target == "knee_sagittal" and published.mapping().channels == ["gastrocmed", "soleus", "knee_sagittal"]


def test_help_lists_the_lsl_commands_when_the_extra_is_installed():
    listed = build_parser().format_help()
    for command in ("lsl", "lsl-replay", "lsl-bench"):
        assert f"    {command}" in listed
