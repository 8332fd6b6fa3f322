"""Transport limits on a real server (service.uvicorn_server, docs/serving.md "Transport limits"):
slow-loris and half-open HTTP connections, idle keep-alive, oversize headers, the connection cap,
the per-address connection budget, WebSocket peers that stop answering pings, and clients that stop
reading. Each is dropped or refused as stated while a healthy streaming session, running throughout,
loses nothing."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections import Counter

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect as connect_async
from websockets.client import ClientProtocol
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect
from websockets.uri import parse_uri

from kneecast.protocol import ServerMessage, encode_binary_frames
from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from tests.common import MODELS

HEADER_TIMEOUT_S, KEEP_ALIVE_S, PING_INTERVAL_S, PING_TIMEOUT_S = 1.0, 1.0, 0.5, 0.5
MAX_CONNECTIONS = 24
CONNECTION_RATE, CONNECTION_BURST = 20.0, 40  # per client address: the healthy side's 127.0.0.1 stays well inside it
SLACK_S = 2.0  # busy shared cores: a timer may fire late, never early


class HealthySession(threading.Thread):
    """A real client streaming 10-frame binary messages every 10 ms (one forecast each, stride 10)."""

    def __init__(self, ws_url: str):
        super().__init__(daemon=True)
        self.ws_url, self.sent, self.forecasts, self.superseded, self.errors = ws_url, 0, [], 0, []
        self.started, self.stop = threading.Event(), threading.Event()

    def run(self) -> None:
        with connect(self.ws_url) as ws:
            ws.send('{"type": "start", "encoding": "binary", "stride": 10}')
            ready = ServerMessage.validate_json(ws.recv(timeout=10))
            self.session = ready.session
            self.started.set()
            reader = threading.Thread(target=self.read, args=(ws,), daemon=True)
            reader.start()
            frames = np.zeros((10, len(ready.channels)), np.float32)
            while not self.stop.is_set():
                ws.send(encode_binary_frames(self.sent * 10, frames))
                self.sent += 1
                time.sleep(0.01)
            time.sleep(0.5)  # the last forecasts arrive
        reader.join(timeout=5)

    def read(self, ws) -> None:
        for text in ws:
            message = ServerMessage.validate_json(text)
            if message.type == "prediction":
                self.forecasts.append(time.monotonic())
                self.superseded += message.stale_replaced  # the real-time policy's drops when inference lags
            elif message.type == "error":
                self.errors.append(message)


@pytest.fixture(scope="module")
def server():
    settings = Settings(
        model_repository=MODELS, model=["focalgatednet-biomechzoo"], warmup_runs=1, idle_timeout_s=600, predict_max_batch=2,
        header_timeout_s=HEADER_TIMEOUT_S, keep_alive_timeout_s=KEEP_ALIVE_S, max_header_bytes=4096,
        ws_ping_interval_s=PING_INTERVAL_S, ws_ping_timeout_s=PING_TIMEOUT_S, max_connections=MAX_CONNECTIONS,
        max_connection_rate=CONNECTION_RATE, connection_burst=CONNECTION_BURST,
    )  # fmt: skip
    with BackgroundServer(settings) as running:
        yield running


@pytest.fixture(scope="module")
def healthy(server):
    session = HealthySession(server.ws_url)
    session.start()
    assert session.started.wait(20)
    yield session
    session.stop.set()
    session.join(timeout=10)
    assert not session.errors, session.errors
    # from the 13th message on (128 frames) every message completes a window: each is forecast or, on a
    # lagging core, superseded by a fresher one (service.slots); none lost, none stalled
    windows = session.sent - 12
    assert windows - 2 <= len(session.forecasts) + session.superseded <= windows, (len(session.forecasts), session.superseded, windows)
    assert max(np.diff(session.forecasts)) < 1.0


def raw_socket(server, address: str | None = None) -> socket.socket:
    """A TCP connection to the server, from a loopback `address` of its own if given (Linux routes 127/8)."""
    source = (address, 0) if address else None
    sock = socket.create_connection((server.settings.host, server.settings.port), timeout=30, source_address=source)
    sock.settimeout(30)
    return sock


def seconds_until_dropped(sock: socket.socket) -> tuple[float, bytes]:
    """Read until the server closes the connection: (seconds it took, what it sent)."""
    began, received = time.monotonic(), b""
    while chunk := sock.recv(65536):
        received += chunk
    return time.monotonic() - began, received


@pytest.mark.parametrize("peer", ["silent", "half-request", "trickle"])
def test_slow_loris_dropped_within_header_timeout(server, healthy, peer):
    sock = raw_socket(server)
    if peer == "half-request":
        sock.sendall(b"GET /v1/models HTTP/1.1\r\nHost: kneecast\r\n")
    if peer == "trickle":  # a byte every 0.3 s: no pace resets the clock, which runs from the first byte
        trickle = threading.Thread(target=lambda: [sock.send(bytes([b])) or time.sleep(0.3) for b in b"GET / HTTP/1.1\r\nX: y"])
        trickle.start()
    took, received = seconds_until_dropped(sock)
    assert received == b"" and HEADER_TIMEOUT_S * 0.9 <= took <= HEADER_TIMEOUT_S + SLACK_S, took
    assert healthy.is_alive() and httpx.get(f"{server.url}/v2/health/ready", timeout=10).status_code == 200


def test_idle_keep_alive_connection_closed(server, healthy):
    sock = raw_socket(server)
    sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: kneecast\r\n\r\n")
    took, received = seconds_until_dropped(sock)
    assert received.startswith(b"HTTP/1.1 200") and b'{"live":true}' in received
    assert KEEP_ALIVE_S * 0.9 <= took <= KEEP_ALIVE_S + SLACK_S, took


def test_oversize_headers_get_431(server, healthy):
    with httpx.Client(base_url=server.url, timeout=10) as http:
        assert http.get("/v2/health/live", headers={"X-Pad": "a" * 3000}).status_code == 200
        r = http.get("/v2/health/live", headers={"X-Pad": "a" * 5000})
        assert r.status_code == 431 and "4096 bytes" in r.text
        assert http.get("/v2/health/live", params={"q": "a" * 5000}).status_code == 431  # the request line counts too


def chunked(body: bytes, size: int = 4096):
    """A body sent without Content-Length (Transfer-Encoding: chunked), so only its bytes tell its size."""
    for start in range(0, len(body), size):
        yield body[start : start + size]


def test_chunked_bodies_capped_while_they_stream_in(server, healthy):
    """The JSON cap for 2 windows of 128 x 5 values is 2 x 128 x 5 x 4 x 16 = 81920 bytes."""
    window = np.zeros((1, 128, 5)).tolist()
    fits = json.dumps({"windows": window}).encode()
    over = json.dumps({"windows": window * 40}).encode()  # 40 windows: ~20x the cap
    v2 = {"inputs": [{"name": "x", "shape": [40, 128, 5], "datatype": "FP32", "data": window * 40}]}
    with httpx.Client(base_url=server.url, timeout=10, headers={"Content-Type": "application/json"}) as http:
        assert http.post("/predict", content=chunked(fits)).status_code == 200
        r = http.post("/predict", content=chunked(over))
        assert r.status_code == 413 and r.json()["detail"][0]["type"] == "batch_too_large" and "81920 bytes" in r.text
        r = http.post("/v2/models/focalgatednet-biomechzoo/infer", content=chunked(json.dumps(v2).encode()))
        assert r.status_code == 400 and "body over 81920 bytes" in r.json()["error"]


def test_connection_cap_answers_503_and_frees_when_loris_dropped(server, healthy):
    idle = [raw_socket(server) for _ in range(MAX_CONNECTIONS)]
    time.sleep(0.2)
    assert httpx.get(f"{server.url}/v2/health/live", timeout=10).status_code == 503
    for sock in idle:
        seconds_until_dropped(sock)  # the header timeout drops them
        sock.close()
    assert httpx.get(f"{server.url}/v2/health/live", timeout=10).status_code == 200


def test_websocket_peer_that_stops_answering_pings_is_dropped(server, healthy):
    """A peer that completes the handshake, starts a session, then never reads again (a dead or
    half-open client): the server's ping goes unanswered and the session ends within interval + timeout."""
    client = ClientProtocol(parse_uri(server.ws_url))
    sock = raw_socket(server)
    client.send_request(client.connect())
    sock.sendall(b"".join(client.data_to_send()))
    while client.handshake_exc is None and not client.events_received() and client.state.name == "CONNECTING":
        client.receive_data(sock.recv(65536))
    client.send_text(b'{"type": "start"}')
    sock.sendall(b"".join(client.data_to_send()))
    with httpx.Client(base_url=server.url, timeout=10) as http:
        deadline = time.monotonic() + 5
        while len(ids := [s["id"] for s in http.get("/v1/sessions").json()["sessions"]]) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(ids) == 2 and healthy.session in ids
        began = time.monotonic()  # from here on nothing is read: no pong goes back
        while len(http.get("/v1/sessions").json()["sessions"]) > 1 and time.monotonic() - began < 10:
            time.sleep(0.05)
        took = time.monotonic() - began
        assert [s["id"] for s in http.get("/v1/sessions").json()["sessions"]] == [healthy.session]
    assert took <= PING_INTERVAL_S + PING_TIMEOUT_S + SLACK_S, took
    sock.close()


def refused_by_budget(server) -> float:
    text = httpx.get(f"{server.url}/metrics", timeout=10).text
    return float(next(line.split()[-1] for line in text.splitlines() if line.startswith('kneecast_connections_refused_total{reason="rate"}')))


def test_an_address_over_its_connection_budget_gets_429_before_parsing(server, healthy):
    """One address opening connections in a loop: the burst is served, then 429 with Retry-After and a
    body naming the address and the budget, written unparsed as its request arrives; the other address's
    session and requests are untouched, and a token later the address is served again."""
    try:
        raw_socket(server, "127.0.0.3").close()
    except OSError as error:
        pytest.skip(f"no second loopback address to connect from: {error}")
    time.sleep(1.5 / CONNECTION_RATE)  # the probe took a token: let it come back, so the loop starts on a full burst
    before = refused_by_budget(server)
    statuses, refusal = [], b""
    for _ in range(CONNECTION_BURST + 30):
        sock = raw_socket(server, "127.0.0.3")
        sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: kneecast\r\nConnection: close\r\n\r\n")
        received = seconds_until_dropped(sock)[1]
        sock.close()
        statuses.append(int(received.split()[1]))
        refusal = received if statuses[-1] == 429 else refusal
    assert statuses[:CONNECTION_BURST] == [200] * CONNECTION_BURST and statuses[-1] == 429, statuses
    assert set(statuses) == {200, 429}
    assert b"retry-after: 1\r\n" in refusal and b"more than 20 new connections per second (bursts of 40) from 127.0.0.3" in refusal
    assert refused_by_budget(server) == before + statuses.count(429)
    assert httpx.get(f"{server.url}/v2/health/ready", timeout=10).status_code == 200  # 127.0.0.1: its own budget
    assert healthy.is_alive() and not healthy.errors
    time.sleep(1.5 / CONNECTION_RATE)
    sock = raw_socket(server, "127.0.0.3")
    sock.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: kneecast\r\nConnection: close\r\n\r\n")
    assert seconds_until_dropped(sock)[1].startswith(b"HTTP/1.1 200")
    sock.close()


def test_a_refused_websocket_client_on_uvloop_sees_429_not_a_broken_handshake(server, healthy):
    """websockets' client on uvloop raises AssertionError, not InvalidStatus, when a 429 and EOF reach it
    before it has sent its handshake (seen in 31 % of refusals when the 429 went out at accept). A
    reconnecting client backs off on a 429; other clients than kneecast.clients (which maps the
    AssertionError to connection_failed) may crash on the AssertionError."""
    uvloop = pytest.importorskip("uvloop")
    uri = f"ws://{server.settings.host}:{server.settings.port}/v1/stream"

    async def outcomes() -> Counter:
        seen = Counter()
        for _ in range(CONNECTION_BURST + 200):
            try:
                async with connect_async(uri, open_timeout=10, local_addr=("127.0.0.4", 0)):
                    seen["open"] += 1
            except InvalidStatus as error:
                seen[error.response.status_code] += 1
            except Exception as error:  # noqa: BLE001 - what the assertion below reports
                seen[type(error).__name__] += 1
        return seen

    try:
        raw_socket(server, "127.0.0.4").close()
    except OSError as error:
        pytest.skip(f"no second loopback address to connect from: {error}")
    seen = uvloop.run(outcomes())
    assert set(seen) == {"open", 429} and seen[429] >= 100, seen
    assert healthy.is_alive() and not healthy.errors


def test_a_burst_of_new_sessions_within_the_budget_all_start(server, healthy):
    """Connections opened together are parsed one per turn of the event loop (service.admission.OnePerTurn),
    the others paused meanwhile: every one of them still gets its `ready`, and the streaming session
    beside them loses nothing."""
    uri = f"ws://{server.settings.host}:{server.settings.port}/v1/stream"

    async def start() -> str:
        async with connect_async(uri, open_timeout=20, local_addr=("127.0.0.5", 0)) as ws:
            await ws.send('{"type": "start", "encoding": "binary"}')
            return ServerMessage.validate_json(await asyncio.wait_for(ws.recv(), 20)).type

    async def burst() -> list[str]:
        return await asyncio.gather(*(start() for _ in range(MAX_CONNECTIONS - 4)))

    try:
        raw_socket(server, "127.0.0.5").close()
    except OSError as error:
        pytest.skip(f"no second loopback address to connect from: {error}")
    assert asyncio.run(burst()) == ["ready"] * (MAX_CONNECTIONS - 4)
    assert healthy.is_alive() and not healthy.errors
