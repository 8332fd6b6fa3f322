"""/v1/sessions and the read-only observer socket against a real server with a bearer token."""

from __future__ import annotations

import asyncio
import json
import struct
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import websockets
from prometheus_client import CollectorRegistry, Counter

from kneecast.protocol import encode_binary_frames
from kneecast.service.background import BackgroundServer
from kneecast.service.observers import OUTBOX, Observer, frame_runs
from kneecast.service.settings import Settings
from tests.common import REPO, walking_frames

TOKEN = "observer-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TIMEOUT = 10.0


@pytest.fixture(scope="module")
def server():
    settings = Settings(model_repository=REPO / "models", warmup_runs=2, auth_token=TOKEN, max_observers=2)
    with BackgroundServer(settings) as running:
        yield running


@pytest.fixture(scope="module")
def trial():
    return walking_frames(5, 600)


def sessions(server) -> list[dict]:
    request = urllib.request.Request(f"{server.url}/v1/sessions", headers=AUTH)
    return json.loads(urllib.request.urlopen(request, timeout=TIMEOUT).read())["sessions"]


async def recv(ws):
    message = await asyncio.wait_for(ws.recv(), TIMEOUT)
    return message if isinstance(message, bytes) else json.loads(message)


async def open_session(server, **start):
    ws = await websockets.connect(server.ws_url, additional_headers=AUTH)
    await ws.send(json.dumps({"type": "start", "encoding": "binary", **start}))
    ready = await recv(ws)
    assert ready["type"] == "ready", ready
    return ws, ready


async def observe(server, session_id: str, **connect):
    connect.setdefault("additional_headers", AUTH)
    ws = await websockets.connect(f"{server.ws_url.rsplit('/', 1)[0]}/sessions/{session_id}/observe", **connect)
    return ws, await recv(ws)


async def stream(ws, frames: np.ndarray, chunk: int = 10) -> list[dict]:
    """Closed loop: each frames message's reply is read before the next is sent."""
    replies = []
    for seq in range(0, len(frames), chunk):
        await ws.send(encode_binary_frames(seq, frames[seq : seq + chunk]))
        replies.append(await recv(ws))
    return replies


def test_sessions_lists_started_sessions_behind_the_token(server, trial):
    async def run():
        unstarted = await websockets.connect(server.ws_url, additional_headers=AUTH)
        ws, ready = await open_session(server)
        await stream(ws, trial[:300])
        listed = sessions(server)
        await ws.close()
        await unstarted.close()
        return ready, listed

    ready, listed = asyncio.run(run())
    assert [s["id"] for s in listed] == [ready["session"]]  # the un-started one is not listed
    (entry,) = listed
    assert entry["model"] == ready["model"] and entry["version"] == ready["version"] and entry["observers"] == 0
    assert entry["age_s"] > 0 and entry["frames_per_s"] == pytest.approx(300 / entry["age_s"])
    with pytest.raises(urllib.error.HTTPError) as denied:
        urllib.request.urlopen(f"{server.url}/v1/sessions", timeout=TIMEOUT)
    assert denied.value.code == 401
    time.sleep(0.2)  # the server notices the close
    assert sessions(server) == []


def test_observer_mirrors_frames_and_forecasts_and_closes_with_its_session(server, trial):
    channels = list(reversed(json.loads(urllib.request.urlopen(urllib.request.Request(f"{server.url}/v1/models", headers=AUTH)).read())
                             ["models"][0]["manifest"]["channels"]))  # fmt: skip
    names = [c["name"] for c in channels]
    frames = np.ascontiguousarray(trial[:, ::-1])  # the client's own channel order

    async def run():
        ws, ready = await open_session(server, channels=names, horizons_ms=[20, 100])
        observer, observing = await observe(server, ready["session"])
        replies = await stream(ws, frames)
        await ws.close()
        mirrored = []
        with pytest.raises(websockets.ConnectionClosedOK):
            while True:
                mirrored.append(await asyncio.wait_for(observer.recv(), TIMEOUT))  # raw: text messages are JSON lines
        return ready, observing, replies, mirrored, observer.close_code

    ready, observing, replies, mirrored, close_code = asyncio.run(run())
    assert observing == {"type": "observing", "session": ready["session"], "target": "knee_sagittal", "ready": ready}
    binary = [m for m in mirrored if isinstance(m, bytes)]
    assert len(binary) < len(frames) // 10  # frames messages merged per flush
    seqs = [struct.unpack_from("<QI", m) for m in binary]
    assert [seq for seq, _ in seqs] == list(np.cumsum([0] + [n for _, n in seqs[:-1]]))  # contiguous runs, in order
    assert b"".join(m[12:] for m in binary) == np.ascontiguousarray(frames, "<f4").tobytes()  # every frame, client order
    lines = [json.loads(line) for m in mirrored if isinstance(m, str) for line in m.split("\n")]
    assert lines == replies  # warming, then every prediction, as sent
    assert sum(r["type"] == "prediction" for r in replies) == (len(frames) - 128) // 10 + 1
    assert close_code == 1000


def test_observers_are_capped_and_need_the_token(server, trial):
    async def run():
        ws, ready = await open_session(server)
        first, _ = await observe(server, ready["session"])
        second, _ = await observe(server, ready["session"])
        listed = sessions(server)
        refusals = [
            await observe(server, ready["session"]),
            await observe(server, "nosuchid"),
            await observe(server, ready["session"], additional_headers={"Authorization": "Bearer wrong"}),
        ]
        await second.close()
        await asyncio.sleep(0.2)
        third, welcome = await observe(server, ready["session"])  # a freed place is taken again
        for socket in (ws, first, third):
            await socket.close()
        return listed, [(reply["code"], reply["message"], sock.close_code) for sock, reply in refusals], welcome

    listed, refusals, welcome = asyncio.run(run())
    assert listed[0]["observers"] == 2
    (full, full_text, full_close), (unknown, unknown_text, unknown_close), (denied, _, denied_close) = refusals
    assert (full, full_close) == ("too_many_observers", 1013) and "limit is 2" in full_text
    assert (unknown, unknown_close) == ("unknown_session", 1008) and "nosuchid" in unknown_text
    assert (denied, denied_close) == ("unauthorized", 1008)
    assert welcome["type"] == "observing"


def test_a_full_outbox_drops_its_oldest_messages_and_counts_them():
    dropped = Counter("dropped", "test", registry=CollectorRegistry())
    observer = Observer(ws=None, dropped_counter=dropped)
    for i in range(OUTBOX + 7):
        observer.offer(f"m{i}")
    assert len(observer.outbox) == OUTBOX and observer.outbox[0] == "m7" and dropped._value.get() == 7


def test_frame_runs_merge_contiguous_messages_only():
    a, b, c = (np.full((n, 2), v, np.float32) for n, v in ((3, 1), (2, 2), (4, 3)))
    runs = frame_runs([(10, a), (13, b), (20, c)])  # 15..19 missing: a new run
    assert [(seq, block.tolist()) for seq, block in runs] == [(10, np.concatenate([a, b]).tolist()), (20, c.tolist())]
