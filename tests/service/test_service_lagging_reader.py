"""A client that stops reading gets no forecasts computed until it catches up (service.slots,
docs/PROTOCOL.md §1.6), on a real server: its keepalive ping waits behind what it has not read, and
once that ping is older than `max_client_lag_s` its windows are dropped before inference."""

from __future__ import annotations

import socket
import threading
import time

import httpx
import numpy as np
from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.uri import parse_uri

from kneecast.protocol import ServerMessage, encode_binary_frames
from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from tests.common import MODELS

MODEL = "focalgatednet-biomechzoo"
PING_INTERVAL_S, MAX_LAG_S = 0.2, 0.3


def windows_and_stale(url: str) -> tuple[float, float]:
    """(windows inferred, windows dropped as stale) so far, from /metrics."""
    values = {}
    for line in httpx.get(f"{url}/metrics", timeout=10).text.splitlines():
        for name in ("kneecast_batch_size_sum", "kneecast_stale_windows_replaced_total"):
            if line.startswith(name + "{") and f'model="{MODEL}"' in line:
                values[name] = float(line.split()[-1])
    return values["kneecast_batch_size_sum"], values["kneecast_stale_windows_replaced_total"]


class Streamer(threading.Thread):
    """Sends one 10-frame binary message every 10 ms (a window each, stride 10) until stopped."""

    def __init__(self, sock: socket.socket, client: ClientProtocol, n_channels: int):
        super().__init__(daemon=True)
        self.sock, self.client, self.n_channels, self.sent = sock, client, n_channels, 0
        self.lock, self.stop = threading.Lock(), threading.Event()

    def run(self) -> None:
        frames = np.zeros((10, self.n_channels), np.float32)
        while not self.stop.is_set():
            with self.lock:
                self.client.send_binary(encode_binary_frames(self.sent * 10, frames))
                self.sock.sendall(b"".join(self.client.data_to_send()))
            self.sent += 1
            time.sleep(0.01)


def test_a_client_that_stops_reading_costs_no_inference_until_it_catches_up():
    settings = Settings(model_repository=MODELS, model=[MODEL], warmup_runs=1, idle_timeout_s=600,
                        ws_ping_interval_s=PING_INTERVAL_S, ws_ping_timeout_s=60, max_client_lag_s=MAX_LAG_S)
    with BackgroundServer(settings) as server:
        client = ClientProtocol(parse_uri(server.ws_url))
        sock = socket.create_connection((server.settings.host, server.settings.port), timeout=10)
        client.send_request(client.connect())
        sock.sendall(b"".join(client.data_to_send()))
        while client.state.name == "CONNECTING":
            client.receive_data(sock.recv(65536))
        client.send_text(b'{"type": "start", "encoding": "binary", "stride": 10}')
        sock.sendall(b"".join(client.data_to_send()))
        texts = []
        while not texts:
            client.receive_data(sock.recv(65536))
            texts = [e.data for e in client.events_received() if isinstance(e, Frame) and e.opcode is Opcode.TEXT]
        ready = ServerMessage.validate_json(texts[0])
        streamer = Streamer(sock, client, len(ready.channels))
        streamer.start()
        # From here on nothing is read: the first ping goes unanswered, and after MAX_LAG_S more every
        # window is dropped before inference.
        time.sleep(PING_INTERVAL_S + MAX_LAG_S + 0.5)
        inferred_before, stale_before, sent_before = *windows_and_stale(server.url), streamer.sent
        time.sleep(2.0)
        inferred_after, stale_after, sent_after = *windows_and_stale(server.url), streamer.sent
        assert sent_after - sent_before >= 100  # the client kept streaming: ~200 windows in 2 s
        assert inferred_after == inferred_before  # none of them computed
        assert stale_after - stale_before >= sent_after - sent_before - 2  # every one counted stale
        # It catches up: reads everything (its library answers the pings), and forecasts resume.
        sock.settimeout(0.2)
        predictions, deadline = [], time.monotonic() + 10
        while time.monotonic() < deadline and not any(p.seq > 10 * sent_after for p in predictions):
            try:
                data = sock.recv(1 << 20)
            except TimeoutError:
                data = None
            with streamer.lock:
                client.receive_data(data) if data else None
                sock.sendall(b"".join(client.data_to_send()))  # the pongs
            predictions += [m for e in client.events_received() if isinstance(e, Frame) and e.opcode is Opcode.TEXT
                            for m in [ServerMessage.validate_json(e.data)] if m.type == "prediction"]  # fmt: skip
        streamer.stop.set()
        streamer.join(timeout=5)
        sock.close()
        resumed = [p for p in predictions if p.seq > 10 * sent_after]
        assert resumed, "no forecast after the client caught up"
        assert sum(p.stale_replaced for p in predictions) >= stale_after - stale_before - 2  # the gap is reported
        assert windows_and_stale(server.url)[0] > inferred_after
