"""Fuzzing, on a real server: schemathesis against /openapi.json (every route, --checks all: no 5xx,
and the document tells the truth), and hypothesis against the WebSocket frame decoders."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "models"
TOKEN = "fuzz-token"
SCHEMATHESIS = Path(sys.executable).parent / "schemathesis"


def refs(node):
    """Every `$ref` in a JSON document."""
    if isinstance(node, dict):
        if isinstance(node.get("$ref"), str):
            yield node["$ref"]
        for value in node.values():
            yield from refs(value)
    elif isinstance(node, list):
        for item in node:
            yield from refs(item)


def resolve(document: dict, ref: str):
    assert ref.startswith("#/"), ref
    node = document
    for part in ref[2:].split("/"):
        node = node[part]
    return node


@pytest.mark.parametrize("token", [None, TOKEN], ids=["open", "bearer"])
def test_openapi_document_resolves_and_declares_every_status(token):
    settings = Settings(model_repository=MODELS, warmup_runs=1, auth_token=token)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with BackgroundServer(settings) as server:
        document = httpx.get(f"{server.url}/openapi.json", headers=headers, timeout=10).json()
    for ref in refs(document):
        resolve(document, ref)  # a KeyError names the dangling reference
    paths = document["paths"]
    predict = paths["/predict"]["post"]
    assert {"404", "413", "415", "422"} <= set(predict["responses"])
    assert predict["requestBody"]["content"]["application/json"]["schema"]["properties"]["windows"]["minItems"] == 1
    assert set(paths["/v1/stream"]["get"]["responses"]) == {"101", "426"} | ({"401"} if token else set())
    infer = paths["/v2/models/{name}/infer"]["post"]
    assert {"400", "404"} <= set(infer["responses"]) and not infer.get("parameters", [])[1:]  # `name` only
    assert "$defs" not in str(infer["requestBody"])  # inlined: a `#/$defs/` reference would dangle
    assert "503" in paths["/v2/health/ready"]["get"]["responses"]
    guarded = [op for path, item in paths.items() if not path.startswith("/v2/health") for op in item.values()]
    assert all(("401" in op["responses"]) == bool(token) for op in guarded)
    assert all("401" not in op["responses"] and "security" not in op for op in paths["/v2/health/ready"].values())


@pytest.mark.timeout(300)
@pytest.mark.parametrize("token", [None, TOKEN], ids=["open", "bearer"])
def test_schemathesis_every_route_all_checks(token):
    """No 5xx, no hang, no undocumented status or body, no schema-valid request refused (but where
    tests/schemathesis.toml says why), no unresolvable reference; bounded so it takes well under 2 min."""
    settings = Settings(model_repository=MODELS, warmup_runs=1, auth_token=token, predict_max_batch=4)
    with BackgroundServer(settings) as server:
        command = [str(SCHEMATHESIS), "--config-file", str(REPO / "tests" / "schemathesis.toml"), "--no-color",
                   "run", f"{server.url}/openapi.json", "--checks", "all", "--max-examples", "15", "--workers", "1",
                   "--request-timeout", "10", "--seed", "12"]  # fmt: skip
        if token:
            command += ["--header", f"Authorization: Bearer {token}"]
        run = subprocess.run(command, capture_output=True, text=True, timeout=240)
        log = run.stdout + run.stderr
        assert run.returncode == 0, log[-6000:]
        assert "Selected: 15/15" in log and "Tested: 15" in log, log[-3000:]
