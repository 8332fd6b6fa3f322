"""POST /predict, KServe v2, /v1/models, /docs, auth and the README's curl examples, on a real server."""

from __future__ import annotations

import json
import re
import subprocess

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from kneecast.service.background import BackgroundServer
from kneecast.service.repository import ModelRepository
from kneecast.service.settings import Settings
from tests.common import MODELS, REPO, readme_commands, walking_frames



@pytest.fixture(scope="module")
def windows(reference):
    data = walking_frames(5)
    return np.stack([data[i : i + reference.seq_len] for i in (0, 300, 600)]).astype(np.float32)


@pytest.fixture(scope="module")
def server():
    with BackgroundServer(Settings(model_repository=MODELS, predict_max_batch=8, warmup_runs=2)) as running:
        yield running


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=10) as client:
        yield client


def test_predict_json_equals_onnxruntime(http, reference, windows):
    r = http.post("/predict", json={"windows": windows.tolist(), "horizons_ms": [100, 20], "trajectory": True})
    assert r.status_code == 200, r.text
    body = r.json()
    expected = reference.run(windows)
    assert body["model"] == "focalgatednet" and body["version"] == reference.version and body["horizons_ms"] == [100.0, 20.0]
    np.testing.assert_allclose(body["predictions"], expected[:, [99, 19]], atol=1e-4, rtol=0)
    np.testing.assert_allclose(body["trajectory"], expected, atol=1e-4, rtol=0)
    assert body["latency_ms"]["total"] >= body["latency_ms"]["inference"] > 0
    many = np.concatenate([windows, windows[::-1], windows[:1]])  # 7 > max_batch (default 1): run in chunks
    r = http.post("/predict", json={"windows": many.tolist(), "trajectory": True})
    np.testing.assert_allclose(r.json()["trajectory"], reference.run(many), atol=1e-4, rtol=0)


@pytest.mark.parametrize("via", ["query", "header"])
def test_predict_octet_stream_equals_onnxruntime(http, reference, windows, via):
    shape = f"{len(windows)},{reference.seq_len},{reference.n_channels}"
    params = {"horizons_ms": "20,60,100"} | ({"shape": shape} if via == "query" else {})
    headers = {"Content-Type": "application/octet-stream"} | ({"X-Shape": shape} if via == "header" else {})
    r = http.post("/predict", content=windows.astype("<f4").tobytes(), params=params, headers=headers)
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["predictions"], reference.run(windows)[:, [19, 59, 99]], atol=1e-4, rtol=0)


def detail(r: httpx.Response) -> dict:
    return r.json()["detail"][0]


def test_predict_errors_name_window_and_index(http, reference, windows):
    seq_len, n = reference.seq_len, reference.n_channels
    good = windows.tolist()
    short = [good[0], good[1][:-1]]
    r = http.post("/predict", json={"windows": short})
    assert r.status_code == 422 and detail(r)["type"] == "wrong_frame_count"
    assert detail(r)["loc"] == ["body", "windows", 1] and f"window 1: expected {seq_len} frames" in detail(r)["msg"]

    narrow = json.loads(json.dumps(good))
    narrow[2][17] = narrow[2][17][:-1]
    r = http.post("/predict", json={"windows": narrow})
    assert detail(r)["type"] == "wrong_channel_count" and detail(r)["loc"] == ["body", "windows", 2, 17]
    assert f"window 2, frame 17: expected {n} channel values, got {n - 1}" == detail(r)["msg"]

    text = json.dumps({"windows": good}).replace(str(good[1][5][3]), "NaN", 1)
    r = http.post("/predict", content=text, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and detail(r)["type"] == "non_finite", r.text
    assert detail(r)["loc"][:3] == ["body", "windows", 1] and "window 1, frame 5" in detail(r)["msg"]

    wrong_type = json.loads(json.dumps(good))
    wrong_type[0][3][2] = "x"
    r = http.post("/predict", json={"windows": wrong_type})
    assert r.status_code == 422 and detail(r)["loc"] == ["body", "windows", 0, 3, 2]

    for body, status, code in [({"windows": []}, 422, "wrong_window_count"),
                               ({"windows": good, "horizons_ms": [250]}, 422, "unsupported_horizon"),
                               ({"windows": good * 3}, 413, "batch_too_large")]:  # fmt: skip
        r = http.post("/predict", json=body)
        assert (r.status_code, detail(r)["type"]) == (status, code), r.text

    raw = windows.astype("<f4").tobytes()
    octet = {"Content-Type": "application/octet-stream"}
    for params, content, code in [({}, raw, "bad_shape"), ({"shape": f"3,{seq_len},{n + 1}"}, raw, "bad_shape"),
                                  ({"shape": f"3,{seq_len},{n}"}, raw[:-4], "wrong_channel_count"),
                                  ({"shape": f"3,{seq_len},{n}", "horizons_ms": "a,b"}, raw, "invalid_message")]:  # fmt: skip
        r = http.post("/predict", content=content, params=params, headers=octet)
        assert (r.status_code, detail(r)["type"]) == (422, code), r.text
    r = http.post("/predict", content=b"x", headers={"Content-Type": "text/plain"})
    assert r.status_code == 415 and detail(r)["type"] == "unsupported_media_type"


def test_kserve_v2(http, reference, windows):
    assert http.get("/v2/health/live").json() == {"live": True}
    assert http.get("/v2/health/ready").json() == {"ready": True}
    assert http.get("/v2").json()["name"] == "kneecast"
    meta = http.get("/v2/models/focalgatednet").json()
    assert meta["versions"] == [str(reference.version)]
    assert meta["inputs"] == [{"name": reference.input_name, "datatype": "FP32", "shape": [-1, reference.seq_len, reference.n_channels]}]
    assert http.get(f"/v2/models/focalgatednet/versions/{reference.version}").status_code == 200
    assert http.get("/v2/models/focalgatednet/ready").json()["ready"] is True

    request = {"id": "7", "inputs": [{"name": reference.input_name, "shape": list(windows.shape), "datatype": "FP32",
                                      "data": windows.reshape(-1).tolist()}]}  # fmt: skip
    r = http.post("/v2/models/focalgatednet/infer", json=request)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["id"] == "7" and out["model_version"] == str(reference.version)
    assert out["outputs"][0]["shape"] == [3, reference.pred_len] and out["outputs"][0]["name"] == reference.output_name
    np.testing.assert_allclose(np.reshape(out["outputs"][0]["data"], (3, -1)), reference.run(windows), atol=1e-4, rtol=0)
    nested = dict(request, inputs=[dict(request["inputs"][0], data=windows.tolist())])
    assert http.post(f"/v2/models/focalgatednet/versions/{reference.version}/infer", json=nested).status_code == 200

    assert http.get("/v2/models/other").status_code == 404
    assert http.post("/v2/models/focalgatednet/versions/99/infer", json=request).status_code == 404
    for change, needle in [({"shape": [3, 10, 40]}, "is not [B"), ({"name": "nope"}, "input 'nope'"),
                           ({"data": [1.0, 2.0]}, "needs"), ({"datatype": "INT8"}, "datatype")]:  # fmt: skip
        bad = dict(request, inputs=[dict(request["inputs"][0], **change)])
        r = http.post("/v2/models/focalgatednet/infer", json=bad)
        assert r.status_code == 400 and needle in r.json()["error"], r.text


def test_models_docs_and_stream_route(http, reference):
    models = http.get("/v1/models").json()["models"]
    assert models[0]["manifest"] == reference.document() and models[0]["ready"] is True
    assert http.get("/docs").status_code == 200
    paths = http.get("/openapi.json").json()["paths"]
    for route in ["/predict", "/v1/models", "/v1/stream", "/metrics", "/v2/health/live", "/v2/health/ready",
                  "/v2/models/{name}", "/v2/models/{name}/infer"]:  # fmt: skip
        assert route in paths, route
    assert "application/octet-stream" in paths["/predict"]["post"]["requestBody"]["content"]
    assert http.get("/v1/stream").status_code == 426


def test_bearer_token_on_every_route_but_health(windows):
    settings = Settings(model_repository=MODELS, auth_token="s3cret", warmup_runs=1)
    with BackgroundServer(settings) as server, httpx.Client(base_url=server.url, timeout=10) as http:
        for path in ["/v1/models", "/metrics", "/docs", "/openapi.json", "/v2/models/focalgatednet"]:
            assert http.get(path).status_code == 401, path
            assert http.get(path, headers={"Authorization": "Bearer wrong"}).status_code == 401, path
            assert http.get(path, headers={"Authorization": "Bearer s3cret"}).status_code == 200, path
        assert http.post("/predict", json={"windows": windows.tolist()}).status_code == 401
        r = http.post("/predict", json={"windows": windows.tolist()}, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 200
        assert http.get("/v2/health/live").status_code == 200 and http.get("/v2/health/ready").status_code == 200
        metrics = http.get("/metrics", headers={"Authorization": "Bearer s3cret"}).text
        denied = [s.value for family in text_string_to_metric_families(metrics) for s in family.samples
                  if s.name == "kneecast_http_requests_total" and s.labels["route"] == "/v1/models" and s.labels["status"] == "401"]  # fmt: skip
        assert denied == [2.0]


def test_readme_curl_examples_run_as_written(server):
    commands = readme_commands()
    assert any("/predict" in c for c in commands) and any("/infer" in c for c in commands)
    for command in commands:
        command = command.replace("localhost:8000", f"127.0.0.1:{server.settings.port}")
        run = subprocess.run(["bash", "-o", "pipefail", "-c", command], cwd=REPO, capture_output=True, text=True, timeout=30)
        assert run.returncode == 0 and run.stdout.strip(), (command, run.stdout, run.stderr)
        if "/metrics" not in command:
            body = json.loads(run.stdout)
            assert "error" not in body and "detail" not in body, (command, body)


def test_int8_variant_by_configuration(windows):
    int8 = ModelRepository(MODELS).load("focalgatednet", variant="int8")
    settings = Settings(model_repository=MODELS, variant="int8", warmup_runs=1)
    with BackgroundServer(settings) as server, httpx.Client(base_url=server.url, timeout=10) as http:
        body = http.post("/predict", json={"windows": windows.tolist(), "trajectory": True}).json()
        assert body["variant"] == "int8"
        np.testing.assert_allclose(body["trajectory"], int8.run(windows), atol=1e-4, rtol=0)
        assert 'variant="int8"' in http.get("/metrics").text


def test_readme_streaming_snippet_runs(server, tmp_path, capsys):
    text = (REPO / "README.md").read_text().split("## Serving\n", 1)[1].split("\n## ", 1)[0]
    code = re.findall(r"```python\n(.*?)```", text, re.S)[0]
    data = walking_frames(1, 200)
    np.save(tmp_path / "my_recording.npy", data)
    code = code.replace("localhost:8000", f"127.0.0.1:{server.settings.port}").replace("my_recording.npy", str(tmp_path / "my_recording.npy"))
    exec(compile(code, "README.md", "exec"), {})
    replies = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["type"] for r in replies].count("prediction") == 8 and replies[0]["type"] == "ready"
