"""A model whose manifest declares `preprocessing` (EMG envelopes): the service filters the raw frames a
client streams exactly as training filtered the recordings, so a streamed forecast equals the offline
forecast of the filtered recording, and /predict filters each window on its own."""

from __future__ import annotations

import asyncio
from pathlib import Path

import httpx
import numpy as np
import pytest

from kneecast.clients.stream import Prediction, StreamClient
from kneecast.gait.c3d import load_c3d
from kneecast.gait.transforms import build_stream_transform, transform_trial
from kneecast.service.background import BackgroundServer
from kneecast.service.repository import ModelRepository
from kneecast.service.settings import Settings

REPO = Path(__file__).resolve().parent.parent
RECORDINGS = REPO.parent / "shared" / "data" / "real" / "biomechzoo"
NAME = "focalgatednet-biomechzoo"
STRIDE = 50


@pytest.fixture(scope="module")
def trial():
    if not RECORDINGS.is_dir():
        pytest.skip(f"{RECORDINGS} is absent (the real recordings live in ../shared/data/real/)")
    return load_c3d(sorted(RECORDINGS.glob("Straight_HC038*.c3d")))[0]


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
