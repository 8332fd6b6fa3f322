"""Trust on a real server (PROTOCOL 1.2): a session that asks for a 90 % interval gets one per horizon,
centred on the forecast at the manifest's calibrated half width at first; the server's live series
equal an offline scoring of the same forecasts against the same frames; and a session with notices is
told when an electrode goes flat mid-stream, within a second, and when it recovers."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
import pytest
import websockets

from kneecast.clients import Prediction, StreamClient
from kneecast.gait.synth import generate_trials
from kneecast.service.background import BackgroundServer
from kneecast.service.repository import ModelRepository
from kneecast.service.settings import Settings
from tests.common import MODELS, require_models, walking_frames
from tests.service.test_service_stream import metric_samples

HORIZONS = [20.0, 60.0, 100.0]


@pytest.fixture(scope="module")
def server():
    require_models()
    with BackgroundServer(Settings(model_repository=MODELS, warmup_runs=1)) as running:
        yield running


async def closed_loop(url: str, frames: np.ndarray, **start) -> tuple[dict, list[dict]]:
    """Send 10-frame messages, each after the previous reply: every window forecast, none stale."""
    async with websockets.connect(url) as ws:
        await ws.send(json.dumps({"type": "start", "model": "focalgatednet", "horizons_ms": HORIZONS, **start}))
        ready = json.loads(await ws.recv())
        predictions = []
        for seq in range(0, len(frames), 10):
            await ws.send(json.dumps({"type": "frames", "seq": seq, "data": frames[seq : seq + 10].tolist()}))
            reply = json.loads(await ws.recv())
            if reply["type"] == "prediction":
                predictions.append(reply)
    return ready, predictions


def series(samples: dict, name: str, **labels) -> float:
    wanted = ",".join(f"{k}={v}" for k, v in sorted({"model": "focalgatednet", "version": "1", **labels}.items()))
    return samples.get(f"{name}{{{wanted}}}", 0.0)


def test_intervals_and_live_scores_equal_an_offline_scoring(server):
    manifest = ModelRepository(MODELS).manifest("focalgatednet")
    knee = manifest.channel_names.index(manifest.target.channel)
    frames = walking_frames(7, 1200)
    before = metric_samples(server.url)
    ready, predictions = asyncio.run(closed_loop(server.ws_url, frames, intervals=[0.9]))
    assert ready["intervals"] == [0.9] and len(predictions) > 50
    after = metric_samples(server.url)

    steps = [int(h) for h in HORIZONS]  # 1 kHz: h ms is output step h
    calibrated = np.asarray(manifest.intervals.half_width_deg["0.9"])[np.array(steps) - 1]
    first = predictions[0]
    (interval,) = first["intervals"]
    assert interval["coverage"] == 0.9
    np.testing.assert_allclose(np.array(first["knee_angle_deg"]) - interval["lower_deg"], calibrated, atol=1e-9)
    np.testing.assert_allclose(np.array(interval["upper_deg"]) - first["knee_angle_deg"], calibrated, atol=1e-9)

    # offline: every forecast whose truth frames were all sent, scored against them
    last_frame = len(frames) - 1
    scored = [p for p in predictions if p["seq"] + steps[-1] <= last_frame]
    for j, (h, k) in enumerate(zip(HORIZONS, steps)):
        errors = np.array([abs(frames[p["seq"] + k, knee] - p["knee_angle_deg"][j]) for p in scored])
        misses = [abs(frames[p["seq"] + k, knee] - p["knee_angle_deg"][j]) > p["knee_angle_deg"][j] - p["intervals"][0]["lower_deg"][j]
                  for p in scored]  # fmt: skip
        label = {"horizon_ms": f"{h:g}"}
        count = series(after, "kneecast_forecast_abs_error_deg_count", **label) - series(before, "kneecast_forecast_abs_error_deg_count", **label)
        total = series(after, "kneecast_forecast_abs_error_deg_sum", **label) - series(before, "kneecast_forecast_abs_error_deg_sum", **label)
        assert count == len(scored)
        assert total == pytest.approx(errors.sum(), rel=1e-5)
        cov = {**label, "coverage": "0.9"}
        assert series(after, "kneecast_interval_forecasts_scored_total", **cov) - series(before, "kneecast_interval_forecasts_scored_total", **cov) == len(scored)
        assert series(after, "kneecast_interval_misses_total", **cov) - series(before, "kneecast_interval_misses_total", **cov) == sum(misses)
        widths = sum(p["intervals"][0]["upper_deg"][j] - p["intervals"][0]["lower_deg"][j] for p in scored)  # the widths sent
        width = series(after, "kneecast_interval_width_deg_total", **cov) - series(before, "kneecast_interval_width_deg_total", **cov)
        assert width == pytest.approx(widths, rel=1e-4)


def test_a_coverage_the_manifest_did_not_calibrate_is_refused_naming_those_it_did(server):
    async def main():
        async with websockets.connect(server.ws_url) as ws:
            await ws.send(json.dumps({"type": "start", "model": "focalgatednet", "intervals": [0.99]}))
            return json.loads(await ws.recv())

    reply = asyncio.run(main())
    assert reply["type"] == "error" and reply["code"] == "unsupported_interval"
    assert "no calibrated 0.99 interval; it has 0.8, 0.9, 0.95" in reply["message"]


def test_the_client_library_asks_for_intervals_and_reads_them(server):
    async def main():
        async with StreamClient(server.ws_url) as client:
            ready = await client.start(model="focalgatednet", horizons_ms=[60], intervals=[0.8, 0.95])
            frames = walking_frames(9, 200)
            for seq in range(0, 200, 10):
                await client.send_frames(frames[seq : seq + 10])
                message = await client.recv()
                if isinstance(message, Prediction):
                    return ready, message

    ready, prediction = asyncio.run(main())
    assert ready.intervals == [0.8, 0.95] and [i.coverage for i in prediction.intervals] == [0.8, 0.95]
    narrow, wide = prediction.intervals
    assert wide.lower_deg[0] < narrow.lower_deg[0] < prediction.knee_angle_deg[0] < narrow.upper_deg[0] < wide.upper_deg[0]


def test_the_client_reads_its_sessions_running_accuracy_and_it_equals_an_offline_scoring(server):
    knee = ModelRepository(MODELS).manifest("focalgatednet").channel_names.index("knee_sagittal")
    frames = walking_frames(14, 1200)

    async def main():
        async with StreamClient(server.ws_url) as client:
            await client.start(model="focalgatednet", horizons_ms=[20, 100], intervals=[0.9])
            assert (await client.accuracy()).forecasts_scored == 0
            predictions = []
            for seq in range(0, len(frames), 10):
                await client.send_frames(frames[seq : seq + 10])
                message = await client.recv()
                if isinstance(message, Prediction):
                    predictions.append(message)
            return predictions, await client.accuracy()

    predictions, accuracy = asyncio.run(main())
    scored = [p for p in predictions if p.seq + 100 < len(frames)]  # whose truth, 100 frames on, the server has
    errors = np.array([[abs(frames[p.seq + k, knee] - p.knee_angle_deg[j]) for j, k in enumerate((20, 100))] for p in scored])
    half = np.array([np.subtract(p.intervals[0].upper_deg, p.knee_angle_deg) for p in scored])
    assert accuracy.horizons_ms == [20.0, 100.0] and accuracy.forecasts_scored == len(scored) > 50
    np.testing.assert_allclose(accuracy.mae_deg, errors.mean(axis=0), atol=1e-4)
    (interval,) = accuracy.intervals
    assert interval.coverage == 0.9
    np.testing.assert_allclose(interval.observed_coverage, (errors <= half + 1e-4).mean(axis=0), atol=1.5 / len(scored))


def test_a_session_that_asks_for_no_interval_sees_no_change(server):
    ready, predictions = asyncio.run(closed_loop(server.ws_url, walking_frames(8, 400)))
    assert "intervals" not in ready and predictions and all("intervals" not in p for p in predictions)


async def stream_with_notices(url: str, frames: np.ndarray) -> list[dict]:
    """Every non-prediction message of a session with notices, streaming 10-frame messages in lockstep."""
    async with websockets.connect(url) as ws:
        await ws.send(json.dumps({"type": "start", "model": "focalgatednet", "notices": True}))
        assert json.loads(await ws.recv())["type"] == "ready"
        messages = []
        for seq in range(0, len(frames), 10):
            await ws.send(json.dumps({"type": "frames", "seq": seq, "data": frames[seq : seq + 10].tolist()}))
            while True:  # a notice comes before the answer to the message that showed it
                reply = json.loads(await ws.recv())
                if reply["type"] != "notice":
                    break
                messages.append(reply)
    return messages


def test_an_electrode_gone_flat_is_noticed_within_a_second_and_its_recovery_too(server):
    manifest = ModelRepository(MODELS).manifest("focalgatednet")
    frames = walking_frames(10, 2400)
    emg = manifest.channel_names.index("gastrocmed")
    frames[1000:1800, emg] = frames[1000, emg]  # disconnected at frame 1000 (1 s), back at 1800
    degraded, recovered = asyncio.run(stream_with_notices(server.ws_url, frames))
    assert degraded == {"type": "notice", "code": "forecast_degraded", "seq": 1499, "channel": "gastrocmed", "reason": "flat"}
    assert degraded["seq"] - 1000 < 1000  # within 1 s at 1 kHz
    assert recovered == {"type": "notice", "code": "forecast_recovered", "seq": 1809, "channel": "gastrocmed", "reason": "flat"}


def seven_seconds(seed: int) -> np.ndarray:
    """One synthetic person standing 2 s, then walking: long enough for a second of scored forecasts.
    Whole 10-frame messages only: each completes a window, so each gets an answer in lockstep."""
    return generate_trials(subjects=1, minutes=0.1, seed=seed, modes=("levelground",))[0].data[:6990]


def test_a_rattling_knee_goniometer_is_noticed_by_the_running_error_and_its_recovery_too(server):
    frames = seven_seconds(10)
    knee = ModelRepository(MODELS).manifest("focalgatednet").channel_names.index("knee_sagittal")
    frames[3000:4000, knee] += np.random.default_rng(0).normal(0.0, 3.0, 1000).astype(np.float32)  # 1 s of a loose goniometer
    notices = asyncio.run(stream_with_notices(server.ws_url, frames))
    assert [(n["code"], n["channel"], n["reason"]) for n in notices] == [
        ("forecast_degraded", "knee_sagittal", "error"), ("forecast_recovered", "knee_sagittal", "error")]
    degraded, recovered = (n["seq"] for n in notices)
    assert 3000 < degraded < 4000 and 4000 < recovered < 6000  # told within the noisy second; back once a clean second is scored


def test_a_clean_stream_raises_no_notice(server):
    assert asyncio.run(stream_with_notices(server.ws_url, seven_seconds(11))) == []


def test_predict_returns_the_calibrated_intervals_when_asked_in_json_and_octet_stream(server):
    manifest = ModelRepository(MODELS).manifest("focalgatednet")
    frames = walking_frames(12, 400)
    windows = np.stack([frames[i : i + manifest.seq_len] for i in (0, 100, 200)]).astype(np.float32)
    half = np.asarray(manifest.intervals.half_width_deg["0.95"])[[19, 99]]  # the 20 and 100 ms steps
    as_json = httpx.post(f"{server.url}/predict", json={"windows": windows.tolist(), "horizons_ms": [20, 100], "intervals": [0.95]})
    as_bytes = httpx.post(f"{server.url}/predict", params={"shape": "3,128,40", "horizons_ms": "20,100", "intervals": "0.95"},
                          content=windows.tobytes(), headers={"Content-Type": "application/octet-stream"})  # fmt: skip
    for answer in (as_json, as_bytes):
        assert answer.status_code == 200, answer.text
        body = answer.json()
        (interval,) = body["intervals"]
        forecast = np.array(body["predictions"])
        assert interval["coverage"] == 0.95 and forecast.shape == (3, 2)
        np.testing.assert_allclose(forecast - interval["lower_deg"], np.broadcast_to(half, (3, 2)), atol=1e-5)
        np.testing.assert_allclose(np.array(interval["upper_deg"]) - forecast, np.broadcast_to(half, (3, 2)), atol=1e-5)
    refused = httpx.post(f"{server.url}/predict", json={"windows": windows.tolist(), "intervals": [0.5]})
    assert refused.status_code == 422 and refused.json()["detail"][0]["type"] == "unsupported_interval"
    assert httpx.post(f"{server.url}/predict", json={"windows": windows.tolist()}).json()["intervals"] is None  # as trajectory


def test_kserve_v2_returns_the_interval_outputs_a_request_names(server):
    manifest = ModelRepository(MODELS).manifest("focalgatednet")
    windows = np.stack([walking_frames(13, 400)[i : i + manifest.seq_len] for i in (0, 150)]).astype(np.float32)
    meta = httpx.get(f"{server.url}/v2/models/focalgatednet").json()
    assert [o["name"] for o in meta["outputs"]] == ["knee_angle_deg", "lower_deg_0.8", "upper_deg_0.8", "lower_deg_0.9",
                                                    "upper_deg_0.9", "lower_deg_0.95", "upper_deg_0.95"]  # fmt: skip
    request = {"inputs": [{"name": "window", "shape": [2, manifest.seq_len, 40], "datatype": "FP32", "data": windows.reshape(-1).tolist()}],
               "outputs": [{"name": "upper_deg_0.9"}, {"name": "knee_angle_deg"}, {"name": "lower_deg_0.9"}]}  # fmt: skip
    answer = httpx.post(f"{server.url}/v2/models/focalgatednet/infer", json=request)
    assert answer.status_code == 200, answer.text
    upper, forecast, lower = (np.reshape(o["data"], o["shape"]) for o in answer.json()["outputs"])
    assert [o["name"] for o in answer.json()["outputs"]] == ["upper_deg_0.9", "knee_angle_deg", "lower_deg_0.9"]
    half = np.asarray(manifest.intervals.half_width_deg["0.9"])
    np.testing.assert_allclose(upper - forecast, np.broadcast_to(half, (2, 100)), atol=1e-4)
    np.testing.assert_allclose(forecast - lower, np.broadcast_to(half, (2, 100)), atol=1e-4)
    plain = httpx.post(f"{server.url}/v2/models/focalgatednet/infer", json=dict(request, outputs=None)).json()
    assert [o["name"] for o in plain["outputs"]] == ["knee_angle_deg"]  # no outputs named: the forecast alone, as before
    refused = httpx.post(f"{server.url}/v2/models/focalgatednet/infer", json=dict(request, outputs=[{"name": "lower_deg_0.5"}]))
    assert refused.status_code == 400 and "offers knee_angle_deg, lower_deg_0.8" in refused.json()["error"]
