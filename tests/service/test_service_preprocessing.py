"""A model whose manifest declares `preprocessing` (EMG envelopes): the service filters the raw frames a
client streams exactly as training filtered the recordings, so a streamed forecast equals the offline
forecast of the filtered recording, and /predict filters each window on its own."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np
import pytest

from kneecast.clients.stream import Prediction, StreamClient
from kneecast.gait.c3d import load_c3d
from kneecast.gait.transforms import build_stream_transform, transform_trial
from kneecast.service.background import BackgroundServer
from kneecast.service.repository import ModelRepository
from kneecast.service.settings import Settings
from tests.common import BIOMECHZOO, REPO

NAME = "focalgatednet-biomechzoo"
STRIDE = 50


@pytest.fixture(scope="module")
def trial():
    if not BIOMECHZOO.is_dir():
        pytest.skip(f"{BIOMECHZOO} is absent (the real recordings live in ../shared/data/real/)")
    return load_c3d(sorted(BIOMECHZOO.glob("Straight_HC038*.c3d")), "biomechzoo")[0]


def test_streamed_raw_emg_is_filtered_as_in_training(trial):
    model = ModelRepository(REPO / "models").load(NAME)
    assert model.manifest.preprocessing and trial.schema.names == model.channel_names
    filtered = transform_trial(trial, model.manifest.preprocessing).data  # the offline path, whole recording
    frames = trial.data[: 128 + 20 * STRIDE].astype(np.float32)

    async def stream(url: str) -> list[Prediction]:
        predictions = []
        async with StreamClient(url) as client:
            await client.start(model=NAME, stride=STRIDE, trajectory=True, encoding="binary")
            for start in range(0, len(frames), STRIDE):  # lock-step: every window is forecast
                await client.send_frames(frames[start : start + STRIDE])
                if start + STRIDE >= 128:
                    while not isinstance(message := await client.recv(timeout=10), Prediction):
                        pass
                    predictions.append(message)
        return predictions

    with BackgroundServer(Settings(model_repository=REPO / "models", model=[NAME], warmup_runs=1)) as running:
        predictions = asyncio.run(stream(running.ws_url))
        raw_window = frames[-128:]
        answer = httpx.post(f"{running.url}/predict?model={NAME}", json={"windows": [raw_window.tolist()], "trajectory": True},
                            timeout=10).json()
    assert [p.seq for p in predictions] == list(range(127, len(frames), STRIDE))
    for prediction in predictions:
        offline = model.run(filtered[prediction.seq - 127 : prediction.seq + 1][None].astype(np.float32))[0]
        np.testing.assert_allclose(prediction.trajectory, offline, atol=1e-3)
    alone = build_stream_transform(model.manifest.preprocessing, model.channel_names).apply(raw_window)
    np.testing.assert_allclose(answer["trajectory"][0], model.run(alone[None])[0], atol=1e-3)
    unfiltered = model.run(raw_window[None])[0]
    assert np.abs(np.asarray(predictions[-1].trajectory) - unfiltered).max() > 0.01  # the filter is not a no-op here


def test_a_c3d_recording_streamed_as_it_arrives_live_is_forecast_as_offline_evaluation_forecasts_it(trial):
    """The file's own streams, each at its own rate and in the order a live lab delivers them (the
    100 Hz knee sample of time t, then the 1 kHz EMG sample of t), sent one sample per message as
    protocol v1.1 sub-streams: the service's aligned frames and forecasts equal the offline path's
    (the C3D loader's held knee, the envelope, the model), frame for frame."""
    import json

    import ezc3d
    import websockets

    from kneecast.gait.c3d import C3DFormat
    from kneecast.protocol import encode_binary_frames

    model = ModelRepository(REPO / "models").load(NAME)
    side, emg = trial.notes["side"], [c.name for c in trial.schema.by_group("emg")]
    labels = {name: source.get("analog") for name, source in C3DFormat.load("biomechzoo").channels.items()}
    raw = ezc3d.c3d(str(BIOMECHZOO / trial.notes["file"]))
    analog_labels = [s.strip() for s in raw["parameters"]["ANALOG"]["LABELS"]["value"]]
    point_labels = [s.strip() for s in raw["parameters"]["POINT"]["LABELS"]["value"]]
    n = 128 + 20 * STRIDE
    emg_mv = np.stack([raw["data"]["analogs"][0, analog_labels.index(labels[c].format(side=side)), :n]
                       for c in emg], axis=1).astype(np.float32) * 1000.0  # volts -> mV, as the loader
    knee = raw["data"]["points"][0, point_labels.index(f"{side}KneeAngles"), : n // 10 + 1, None].astype(np.float32)
    offline = transform_trial(trial, model.manifest.preprocessing).data

    async def live(url: str) -> list[dict]:
        predictions = []
        async with websockets.connect(url) as ws:
            streams = [{"name": "emg", "rate_hz": 1000.0, "channels": emg}, {"name": "knee", "rate_hz": 100.0,
                                                                            "channels": ["knee_sagittal"]}]
            await ws.send(json.dumps({"type": "start", "model": NAME, "streams": streams, "stride": STRIDE,
                                      "trajectory": True, "encoding": "binary"}))
            assert json.loads(await ws.recv())["channels"] == model.channel_names
            for j in range(n):
                if j % 10 == 0:
                    await ws.send(encode_binary_frames(j // 10, knee[j // 10 : j // 10 + 1], 1))
                await ws.send(encode_binary_frames(j, emg_mv[j : j + 1], 0))
                if j >= 127 and (j - 127) % STRIDE == 0:  # lock-step: this frame completes a window
                    while (message := json.loads(await asyncio.wait_for(ws.recv(), 10)))["type"] != "prediction":
                        pass
                    predictions.append(message)
        return predictions

    with BackgroundServer(Settings(model_repository=REPO / "models", model=[NAME], warmup_runs=1)) as running:
        predictions = asyncio.run(live(running.ws_url))
    assert [p["seq"] for p in predictions] == list(range(127, n, STRIDE))
    for prediction in predictions:
        window = offline[prediction["seq"] - 127 : prediction["seq"] + 1][None].astype(np.float32)
        np.testing.assert_allclose(prediction["trajectory"], model.run(window)[0], atol=1e-3)
