"""The model repository extension (docs/PROTOCOL.md §3.1) on a real server: index, load and unload
while sessions stream, and each bad request refused with its code and nothing changed."""

from __future__ import annotations

import asyncio
import json
import shutil

import httpx
import pytest

from kneecast.clients.stream import KneecastError, Prediction, StreamClient
from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from tests.common import MODELS, walking_frames


def repository_with_two_versions(tmp_path):
    """focalgatednet 1 as shipped, and a version 2 of the same files (its manifest saying 2), plus a
    version 3 whose manifest still says 1: it fails verification."""
    root = tmp_path / "models"
    shutil.copytree(MODELS / "focalgatednet" / "1", root / "focalgatednet" / "1")
    for version, says in ((2, 2), (3, 1)):
        folder = root / "focalgatednet" / str(version)
        shutil.copytree(root / "focalgatednet" / "1", folder)
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["version"] = says
        (folder / "manifest.json").write_text(json.dumps(manifest))
    return root


def post(server, path: str, body=None, token: str | None = None) -> httpx.Response:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    content = body if isinstance(body, (str, bytes)) else (json.dumps(body) if body is not None else b"")
    return httpx.post(f"{server.url}{path}", content=content, headers=headers, timeout=30)


def states(server) -> dict[str, tuple[str, str]]:
    return {e["version"]: (e["state"], e["reason"]) for e in post(server, "/v2/repository/index").json()}


def served_versions(server) -> list[int]:
    return sorted(m["version"] for m in httpx.get(f"{server.url}/v1/models", timeout=10).json()["models"])


def test_without_model_control_the_index_answers_and_nothing_changes(tmp_path):
    root = repository_with_two_versions(tmp_path)
    with BackgroundServer(Settings(model_repository=root, model=["focalgatednet:1"], warmup_runs=1)) as server:
        assert states(server) == {"1": ("READY", ""), "2": ("UNAVAILABLE", "not loaded"), "3": ("UNAVAILABLE", "not loaded")}
        refused = post(server, "/v2/repository/models/focalgatednet/load")
        assert refused.status_code == 403 and "--model-control none" in refused.json()["error"]
        assert post(server, "/v2/repository/models/focalgatednet/unload").status_code == 403
        assert served_versions(server) == [1]
        assert httpx.get(f"{server.url}/v2", timeout=10).json()["extensions"] == ["model_repository"]


def test_each_bad_request_gets_its_code_and_changes_nothing(tmp_path):
    root = repository_with_two_versions(tmp_path)
    with BackgroundServer(Settings(model_repository=root, model=["focalgatednet:1"], warmup_runs=1, model_control="explicit")) as server:
        failed = post(server, "/v2/repository/models/focalgatednet/load", {"parameters": {"version": 3}})
        assert failed.status_code == 409 and "manifest says 'focalgatednet' version 1 but lives in focalgatednet/3" in failed.json()["error"]
        assert states(server)["3"][0] == "UNAVAILABLE" and states(server)["3"][1].startswith("load failed: ")
        missing = post(server, "/v2/repository/models/focalgatednet/load", {"parameters": {"version": 9}})
        assert missing.status_code == 404 and "has no version 9 in the repository; it has [1, 2, 3]" in missing.json()["error"]
        assert post(server, "/v2/repository/models/nosuch/load").status_code == 404
        last = post(server, "/v2/repository/models/focalgatednet/unload")
        assert last.status_code == 409 and "last served version" in last.json()["error"]
        for body in ("{not json", {"parameters": {"versio": 2}}, {"parameters": {"version": 0}}, {"parameters": {"version": "2"}}, {"ready": True}):
            malformed = post(server, "/v2/repository/models/focalgatednet/load", body)
            assert malformed.status_code == 400 and malformed.json()["error"], body
        assert served_versions(server) == [1] and states(server)["1"] == ("READY", "")
        metrics = httpx.get(f"{server.url}/metrics", timeout=10).text
        assert 'kneecast_errors_total{code="model_load_failed",model="",version=""} 1.0' in metrics


def test_the_repository_routes_need_the_token(tmp_path):
    root = repository_with_two_versions(tmp_path)
    with BackgroundServer(Settings(model_repository=root, model=["focalgatednet:1"], warmup_runs=1, model_control="explicit",
                                   auth_token="s3cret")) as server:  # fmt: skip
        assert post(server, "/v2/repository/index").status_code == 401
        assert post(server, "/v2/repository/models/focalgatednet/load", {"parameters": {"version": 2}}).status_code == 401
        assert post(server, "/v2/repository/models/focalgatednet/load", {"parameters": {"version": 2}}, token="s3cret").status_code == 200


async def stream(url: str, frames, version: int | None, out: dict, started: asyncio.Event | None = None) -> None:
    """One session at 1 kHz in chunks of 10 frames: its ready version, forecasts and the error that ended it."""
    async with StreamClient(url) as client:
        ready = await client.start(stride=10, encoding="binary", version=version)
        out["version"], out["forecasts"], out["error"] = ready.version, 0, None
        if started is not None:
            started.set()

        async def receive():
            while True:
                try:
                    message = await client.recv()
                except KneecastError as error:
                    out["error"] = error
                    await client.ws.wait_closed()
                    out["close_code"] = client.ws.close_code
                    return
                out["forecasts"] += isinstance(message, Prediction)

        receiving = asyncio.create_task(receive())
        try:
            for start in range(0, len(frames), 10):
                try:
                    await client.send_frames(frames[start : start + 10])
                except KneecastError:  # the server closed the session: the receiver has its reason
                    await receiving
                    return
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.3)
        finally:
            receiving.cancel()


def test_a_new_version_takes_new_sessions_and_an_unload_moves_or_drains_the_old_ones(tmp_path):
    root = repository_with_two_versions(tmp_path)
    frames = walking_frames(3, 3000)
    with BackgroundServer(Settings(model_repository=root, model=["focalgatednet:1"], warmup_runs=1, model_control="explicit")) as server:

        async def scenario():
            old, pinned, new = {}, {}, {}
            first = asyncio.Event()
            streaming = [asyncio.create_task(stream(server.ws_url, frames, None, old, first))]
            await first.wait()
            loaded = await asyncio.to_thread(post, server, "/v2/repository/models/focalgatednet/load", {"parameters": {"version": 2}})
            assert loaded.status_code == 200 and loaded.json() == {"name": "focalgatednet", "version": "2", "state": "READY", "reason": ""}
            streaming += [asyncio.create_task(stream(server.ws_url, frames, None, new)),
                          asyncio.create_task(stream(server.ws_url, frames, 1, pinned))]  # fmt: skip
            await asyncio.sleep(1.0)
            unloaded = await asyncio.to_thread(post, server, "/v2/repository/models/focalgatednet/unload", {"parameters": {"version": 1}})
            assert unloaded.status_code == 200 and unloaded.json()[0]["reason"] == "unloaded"
            listed = await asyncio.to_thread(httpx.get, f"{server.url}/v1/sessions", timeout=10)
            assert sorted(s["version"] for s in listed.json()["sessions"]) == [2, 2]  # the unpinned old one moved
            await asyncio.gather(*streaming)
            return old, pinned, new

        old, pinned, new = asyncio.run(scenario())
        assert (old["version"], pinned["version"], new["version"]) == (1, 1, 2)  # unpinned sessions take the new version
        # the pinned session: forecasts until the unload, then the code that says so, close 1001
        assert pinned["forecasts"] > 50 and pinned["error"].code == "model_unloaded" and pinned["close_code"] == 1001
        for kept in (old, new):  # the unpinned session of version 1 went on with version 2 and never noticed
            assert kept["error"] is None and kept["forecasts"] >= 0.95 * (3000 - 128) / 10
        assert served_versions(server) == [2] and states(server)["1"] == ("UNAVAILABLE", "unloaded")
        metrics = httpx.get(f"{server.url}/metrics", timeout=10).text
        assert 'version="1"' not in metrics and 'kneecast_model_info{model="focalgatednet",runtime="onnxruntime",variant="fp32",version="2"} 1.0' in metrics


@pytest.mark.parametrize("control", ["poll"])
def test_polling_loads_a_new_highest_version_as_it_appears(tmp_path, control):
    root = repository_with_two_versions(tmp_path)
    shutil.rmtree(root / "focalgatednet" / "3")
    shutil.move(root / "focalgatednet" / "2", tmp_path / "v2")
    with BackgroundServer(Settings(model_repository=root, warmup_runs=1, model_control=control, repository_poll_s=0.2)) as server:
        assert served_versions(server) == [1]
        shutil.move(tmp_path / "v2", root / "focalgatednet" / "2")
        for _ in range(50):
            if served_versions(server) == [1, 2]:
                break
            asyncio.run(asyncio.sleep(0.1))
        assert served_versions(server) == [1, 2]
