"""Many models in one server: a two-model repository, streamed to both at once through one real server;
model choice on every route; per-model serving policy from the manifest's `serving` block."""

from __future__ import annotations

import asyncio
import json
import shutil
import threading
import urllib.request
from pathlib import Path

import httpx
import numpy as np
import pytest

from kneecast.cli import build_parser
from kneecast.clients import KneecastError, Prediction, StreamClient
from kneecast.service.background import BackgroundServer
from kneecast.service.cli import settings_from_args
from kneecast.service.repository import ModelArtifactError, ModelRepository
from kneecast.service.runtime import load_models
from kneecast.service.settings import Settings, parse_model_ref, resolve_serving
from tests.common import MODELS, walking_frames

SMALL_SERVING = {"variant": "int8", "max_batch": 3, "inference_workers": 1, "graph_optimization": "extended"}


@pytest.fixture(scope="module")
def two_models(tmp_path_factory) -> Path:
    """The bundled model copied as `big` (as it ships, but under another name: neither is the bundled
    default) and as `small`, whose manifest asks for its own serving policy."""
    root = tmp_path_factory.mktemp("repository")
    for name, serving in (("big", None), ("small", SMALL_SERVING)):
        shutil.copytree(MODELS / "focalgatednet", root / name)
        manifest_path = root / name / "1" / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        manifest["name"] = name
        if serving is not None:
            manifest["serving"] = serving
        manifest_path.write_text(json.dumps(manifest))
    return root


@pytest.fixture(scope="module")
def server(two_models):
    with BackgroundServer(Settings(model_repository=two_models, warmup_runs=1)) as running:  # defaults: max_batch 1, 2 workers
        yield running


@pytest.fixture(scope="module")
def trial():
    return walking_frames(4, 400)


def test_manifest_serving_block_sets_that_models_engine(two_models, server):
    big, small = server.runtime.pick("big"), server.runtime.pick("small")
    assert (small.serving.variant, small.serving.max_batch, small.serving.inference_workers) == ("int8", 3, 1)
    assert small.model.variant == "int8" and small.engine.max_batch == 3 and small.serving.graph_optimization == "extended"
    assert (big.serving.variant, big.serving.max_batch, big.serving.inference_workers) == ("fp32", 1, 2)
    names = sorted(t.name for t in threading.enumerate() if t.name.startswith("kneecast-engine-small-"))
    assert names == ["kneecast-engine-small-0"]
    # precedence: a setting given explicitly beats the manifest, the manifest beats the default
    policy = ModelRepository(two_models).load("small").serving
    assert resolve_serving(Settings(), policy).max_batch == 3
    assert resolve_serving(Settings(max_batch=4), policy).max_batch == 4
    assert resolve_serving(Settings(max_batch=4), policy).variant == "int8"
    assert resolve_serving(Settings()).graph_optimization == "basic" and resolve_serving(Settings(variant="int8")).graph_optimization == "all"


def test_streams_to_both_models_at_once(two_models, server, trial):
    references = {"big": ModelRepository(two_models).load("big"),
                  "small": ModelRepository(two_models).load("small", variant="int8")}  # fmt: skip

    async def session(model: str, scale: float):
        data = trial * scale
        async with StreamClient(server.ws_url) as client:
            ready = await client.start(model=model, encoding="binary", trajectory=True)
            predictions = []
            for offset in range(0, len(data), 10):  # closed loop: every window is forecast
                await client.send_frames(data[offset : offset + 10])
                message = await client.recv(timeout=10)
                if isinstance(message, Prediction):
                    predictions.append(message)
            return ready, data, predictions

    async def main():
        return await asyncio.gather(*(session(model, 1 + 0.1 * i) for i, model in enumerate(["big", "small"] * 2)))

    for ready, data, predictions in asyncio.run(main()):
        reference = references[ready.model]
        assert ready.variant == reference.variant and len(predictions) == (len(data) - reference.seq_len) // 10 + 1
        windows = np.stack([data[p.seq - reference.seq_len + 1 : p.seq + 1] for p in predictions]).astype(np.float32)
        np.testing.assert_allclose([p.trajectory for p in predictions], reference.run(windows), atol=1e-4, rtol=0)
        assert all(p.batch_size <= (3 if ready.model == "small" else 1) for p in predictions)
    metrics = urllib.request.urlopen(f"{server.url}/metrics", timeout=10).read().decode()
    for model in ("big", "small"):
        assert f'kneecast_predictions_sent_total{{model="{model}",source="stream",version="1"}}' in metrics


def test_every_route_picks_a_model_and_none_means_unknown_model(two_models, server, trial):
    window = trial[None, :128].astype(np.float32)
    small = ModelRepository(two_models).load("small", variant="int8")
    with httpx.Client(base_url=server.url, timeout=10) as http:
        listed = http.get("/v1/models").json()["models"]
        assert sorted((m["name"], m["variant"]) for m in listed) == [("big", "fp32"), ("small", "int8")]
        assert {m["name"]: m["manifest"]["serving"] for m in listed if m["name"] == "small"} == {"small": SMALL_SERVING}
        r = http.post("/predict", params={"model": "small", "version": 1}, json={"windows": window.tolist(), "trajectory": True})
        assert r.status_code == 200 and r.json()["model"] == "small", r.text
        np.testing.assert_allclose(r.json()["trajectory"], small.run(window), atol=1e-4, rtol=0)
        unnamed = http.post("/predict", json={"windows": window.tolist()})
        assert unnamed.status_code == 404 and unnamed.json()["detail"][0]["type"] == "unknown_model"
        assert "'big' version 1, 'small' version 1" in unnamed.json()["detail"][0]["msg"]
        assert http.post("/predict", params={"model": "nope"}, json={"windows": window.tolist()}).status_code == 404
        for name in ("big", "small"):
            assert http.get(f"/v2/models/{name}").json()["name"] == name
            assert http.get(f"/v2/models/{name}/versions/1/ready").json()["ready"] is True
        assert http.get("/v2/models/small/versions/2").status_code == 404
        assert 'kneecast_model_info{model="small",runtime="onnxruntime",variant="int8",version="1"} 1.0' in http.get("/metrics").text

    async def unnamed_start():
        async with StreamClient(server.ws_url) as client:
            with pytest.raises(KneecastError) as error:
                await client.start()
            assert error.value.code == "unknown_model" and "'small' version 1" in error.value.message
            assert (await client.start(model="small")).model == "small"  # the session is still startable

    asyncio.run(unnamed_start())


def test_model_selection_flags_env_and_default(two_models, monkeypatch):
    args = build_parser().parse_args(["serve", "--model", "small", "--model", "focalgatednet:1", "--default-model", "small"])
    settings = settings_from_args(args)
    assert settings.model == ["small", "focalgatednet:1"] and settings.default_model == "small"
    monkeypatch.setenv("KNEECAST_MODEL", "small:1,big")
    assert settings_from_args(build_parser().parse_args(["serve"])).model == ["small:1", "big"]
    assert [parse_model_ref(r) for r in ("a", "a:3")] == [("a", None), ("a", 3)]
    with pytest.raises(ValueError, match="'a:x'"):
        parse_model_ref("a:x")
    only = load_models(Settings(model_repository=two_models, model=["small:1"]))
    assert [(m.name, m.version, m.variant) for m in only] == [("small", 1, "int8")]
    with pytest.raises(ModelArtifactError, match="no version 2"):
        load_models(Settings(model_repository=two_models, model=["small:2"]))
    with BackgroundServer(Settings(model_repository=two_models, default_model="small", warmup_runs=1)) as running:
        window = np.zeros((1, 128, 40), np.float32).tolist()
        assert httpx.post(f"{running.url}/predict", json={"windows": window}, timeout=10).json()["model"] == "small"
    with pytest.raises(ModelArtifactError, match="--default-model other"):
        BackgroundServer(Settings(model_repository=two_models, default_model="other", warmup_runs=1))


def test_a_bad_serving_block_refuses_the_start_naming_the_file(two_models, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(two_models / "small", root / "small")
    manifest_path = root / "small" / "1" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    for field, bad in (("max_batch", 0), ("variant", "fp16")):
        manifest_path.write_text(json.dumps({**manifest, "serving": {field: bad}}))
        with pytest.raises(ModelArtifactError) as error:
            load_models(Settings(model_repository=root))
        assert str(manifest_path) in str(error.value) and f"serving.{field}" in str(error.value)


def test_the_bundled_model_answers_unnamed_requests_among_several(two_models, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(two_models / "small", root / "small")
    shutil.copytree(MODELS / "focalgatednet", root / "focalgatednet")
    with BackgroundServer(Settings(model_repository=root, warmup_runs=1)) as running:
        window = np.zeros((1, 128, 40), np.float32).tolist()
        assert httpx.post(f"{running.url}/predict", json={"windows": window}, timeout=10).json()["model"] == "focalgatednet"
