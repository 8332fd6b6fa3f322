"""The live page (/ui/) against a real server with a bearer token: its routes, the browser's token
subprotocol, and headless Chromium playing a synthetic recording (docs/ui.md)."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import struct
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import websockets

from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from kneecast.gait.synth import generate_trials
from kneecast.protocol import encode_binary_frames
from kneecast.loadtest.headless_page import find_chromium, play_page, watch_page
from tests.common import REPO

TOKEN = "s3cret t0ken/+="  # a space and base64's own characters: the subprotocol must carry any token
TIMEOUT = 10.0


@pytest.fixture(scope="module")
def server():
    settings = Settings(model_repository=REPO / "models", warmup_runs=2, auth_token=TOKEN)
    with BackgroundServer(settings) as running:
        yield running


@pytest.fixture(scope="module")
def chromium():
    """The Debian package `chromium` (`make test` installs it, loudly, or stops and says so)."""
    found = find_chromium()
    if found is None:
        pytest.skip("no Chromium: `make system-packages` installs it (needs root and apt-get)")
    return found


def get(url: str, token: str | None = None) -> tuple[int, bytes, dict]:
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"} if token else {})
    try:
        with urllib.request.urlopen(request, timeout=TIMEOUT) as response:
            return response.status, response.read(), dict(response.headers)
    except urllib.error.HTTPError as error:
        return error.code, error.read(), dict(error.headers)


def token_subprotocol(token: str) -> str:
    return "kneecast.bearer." + base64.urlsafe_b64encode(token.encode()).decode().rstrip("=")


def test_page_files_are_public_and_everything_else_keeps_the_token(server):
    status, body, headers = get(f"{server.url}/ui")  # redirected to /ui/
    assert status == 200 and b'<script src="app.js">' in body
    for name, kind in (("app.js", "javascript"), ("sender.js", "javascript"), ("style.css", "text/css")):
        status, body, headers = get(f"{server.url}/ui/{name}")
        assert status == 200 and kind in headers["content-type"] and body
    assert get(f"{server.url}/ui/nothing.js")[0] == 404
    for path in ("/v1/models", "/v1/recordings/synthetic?seconds=1", "/metrics"):
        assert get(f"{server.url}{path}")[0] == 401, path
        assert get(f"{server.url}{path}", "wrong")[0] == 401, path


def test_synthetic_recording_route(server):
    status, body, headers = get(f"{server.url}/v1/recordings/synthetic?mode=stair&seconds=2&seed=4", TOKEN)
    assert status == 200 and headers["content-type"] == "application/vnd.kneecast.recording"
    (header_bytes,) = struct.unpack_from("<I", body)
    assert header_bytes % 4 == 0  # the values start aligned
    header = json.loads(body[4 : 4 + header_bytes])
    values = np.frombuffer(body, "<f4", offset=4 + header_bytes).reshape(header["frames"], len(header["channels"]))
    model = json.loads(get(f"{server.url}/v1/models", TOKEN)[1])["models"][0]
    assert sorted(header["channels"]) == sorted(c["name"] for c in model["manifest"]["channels"])
    assert header["frames"] == 2000 and header["target"] == model["manifest"]["target"]["channel"]
    knee = values[:, header["channels"].index(header["target"])]
    assert np.isfinite(values).all() and 0 < np.ptp(knee) < 120  # degrees of a real-looking knee
    status, body, _ = get(f"{server.url}/v1/recordings/synthetic?mode=swimming", TOKEN)
    assert status == 422 and "swimming" in body.decode() and "levelground" in body.decode()
    assert get(f"{server.url}/v1/recordings/synthetic?seconds=0", TOKEN)[0] == 422


async def open_stream(server, **connect):
    """(the accepted subprotocol, the first reply, the socket); an unauthorized socket may close before `start` goes out."""
    async with websockets.connect(server.ws_url, **connect) as ws:
        try:
            await ws.send(json.dumps({"type": "start", "encoding": "binary"}))
        except websockets.ConnectionClosed:
            pass
        return ws.subprotocol, json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT)), ws


def test_token_as_subprotocol_header_still_works_and_the_token_is_never_echoed(server):
    subprotocol, reply, _ = asyncio.run(open_stream(server, subprotocols=["kneecast.v1", token_subprotocol(TOKEN)]))
    assert reply["type"] == "ready" and subprotocol == "kneecast.v1"
    subprotocol, reply, _ = asyncio.run(open_stream(server, additional_headers={"Authorization": f"Bearer {TOKEN}"}))
    assert reply["type"] == "ready" and subprotocol is None
    for offered in ([token_subprotocol("wrong")], ["kneecast.bearer.***"], ["kneecast.v1"], []):
        subprotocol, reply, ws = asyncio.run(open_stream(server, subprotocols=["kneecast.v1", *offered]))
        assert reply["type"] == "error" and reply["code"] == "unauthorized" and "kneecast.bearer." in reply["message"]
        assert ws.close_code == 1008 and subprotocol == "kneecast.v1", offered


def plot_pixels(png: bytes, plot: dict, colour: str) -> int:
    """Pixels of the plot's curves (its left 85%: not the legend) within a small distance of `colour` (#rrggbb)."""
    from matplotlib.image import imread

    top, left = round(plot["top"]), round(plot["left"])
    image = imread(io.BytesIO(png), format="png")[top : top + round(plot["height"]), left : left + round(0.85 * plot["width"]), :3]
    target = np.array([int(colour[i : i + 2], 16) for i in (1, 3, 5)]) / 255
    return int((np.abs(image - target).max(axis=-1) < 0.08).sum())


def test_chromium_plays_the_page_and_draws_forecasts(server, chromium, tmp_path):
    snapshot, png, page_errors = asyncio.run(play_page(server.url, TOKEN, seconds=5, horizons_ms="20,60,100", chromium=chromium))
    (tmp_path / "ui.png").write_bytes(png)
    assert page_errors == [] and snapshot["error"] is None and snapshot["mode"] == "done"
    assert snapshot["received"] == 5000 and snapshot["horizons_ms"] == [20, 60, 100]
    # 100 Hz forecasts for the ~4.9 s after warm-up; a busy machine drops stale ones by design (PROTOCOL §1.6)
    assert 50 <= snapshot["predictions"] + snapshot["stale"] and snapshot["predictions"] >= 50
    assert snapshot["drawnForecastPoints"] > 0 and snapshot["drawnFrames"] > 0
    assert all(n >= 40 for n in snapshot["scored"])
    # the model calibrated a 90 % interval, so the page asked for it, shades it and counts the truths inside
    assert snapshot["intervals"] == [0.9] and snapshot["drawnBandPoints"] > 0
    assert all(0.6 <= inside / n <= 1.0 for inside, n in zip(snapshot["inside"], snapshot["scored"])), snapshot["inside"]
    assert all(mae is not None and np.isfinite(mae) and mae < 10 for mae in snapshot["mae"]), snapshot["mae"]
    assert snapshot["sendLagMs"]["n"] > 0 and np.isfinite(snapshot["sendLagMs"]["p99"])
    colours = json.loads((REPO / "service/ui/app.js").read_text().split("const COLORS = ", 1)[1].split(";", 1)[0])
    for colour in colours[:3]:  # one line per horizon, in its colour
        assert plot_pixels(png, snapshot["plot"], colour) > 200, colour
    assert plot_pixels(png, snapshot["plot"], "#e6e8ee") > 200  # the knee angle
    assert plot_pixels(png, snapshot["plot"], "#12ab34") == 0  # a colour the page never draws: the count can fail


async def stream_once_watched(server, frames: np.ndarray, session_id: asyncio.Future) -> list[dict]:
    """A 1 kHz session (10 frames every 10 ms) that starts sending once someone observes it."""
    headers = {"Authorization": f"Bearer {TOKEN}"}
    async with websockets.connect(server.ws_url, additional_headers=headers) as ws:
        await ws.send(json.dumps({"type": "start", "encoding": "binary"}))
        ready = json.loads(await ws.recv())
        session_id.set_result(ready["session"])
        while not any(s["observers"] for s in json.loads((await asyncio.to_thread(get, f"{server.url}/v1/sessions", TOKEN))[1])["sessions"]):
            await asyncio.sleep(0.1)
        t0 = time.perf_counter()
        for k, seq in enumerate(range(0, len(frames), 10)):
            await asyncio.sleep(max(0.0, t0 + k / 100 - time.perf_counter()))
            await ws.send(encode_binary_frames(seq, frames[seq : seq + 10]))
        await asyncio.sleep(0.3)
    return ready


def test_chromium_watches_a_session_someone_else_opened(server, chromium):
    frames = generate_trials(subjects=1, minutes=0.1, seed=8, modes=("ramp",))[0].data[:4000]

    async def run():
        session_id = asyncio.get_running_loop().create_future()
        streaming = asyncio.create_task(stream_once_watched(server, frames, session_id))
        watched = await watch_page(server.url, await session_id, TOKEN, chromium=chromium)
        return await streaming, watched

    ready, (snapshot, png, page_errors) = asyncio.run(run())
    assert page_errors == [] and snapshot["error"] is None and snapshot["mode"] == "done"
    assert snapshot["received"] == 4000 and snapshot["horizons_ms"] == ready["horizons_ms"]
    assert snapshot["predictions"] >= 50 and snapshot["drawnForecastPoints"] > 0
    assert all(mae is not None and np.isfinite(mae) and mae < 10 for mae in snapshot["mae"]), snapshot["mae"]
    assert snapshot["sendLagMs"]["n"] == 0  # an observer sends nothing
