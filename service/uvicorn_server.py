"""The uvicorn server around the app, with kneecast's graceful shutdown and transport limits."""

from __future__ import annotations

import asyncio
import socket
import time

import uvicorn
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.exceptions import PayloadTooBig

from .admission import ConnectionRate, OnePerTurn
from .app import create_app
from .metrics import Metrics
from .runtime import Runtime
from .settings import Settings
from .slots import CLIENT_LAG_EXTENSION


class GracefulServer(uvicorn.Server):
    """uvicorn closes WebSockets with 1012 at once on shutdown. Instead: stop accepting, let every
    session send its in-flight predictions and close it with 1001, then let uvicorn finish HTTP."""

    def __init__(self, config: uvicorn.Config, runtime: Runtime):
        super().__init__(config)
        self.runtime = runtime

    async def shutdown(self, sockets=None):
        for server in self.servers:
            server.close()
        await self.runtime.drain()
        await super().shutdown(sockets)


REFUSED_LINGER_S = 1.0  # how long a refused connection waits for its client's EOF before closing anyway


class HeadersTooLarge(Exception):
    pass


class BoundedHttpProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with the limits it lacks:
    - it waits forever for a request that never completes (a slow loris, a half-open socket) and takes
      headers of any size: here a request line and headers must be complete within `header_timeout_s`
      of their first byte (of the connection's opening, for its first request) and within
      `max_header_bytes`, else the connection is dropped (431);
    - any client may open connections as fast as it likes: here one address over its `admission`
      budget gets a 429 before a byte of its request is parsed (service.admission);
    - a burst of new connections is parsed back to back: here their first requests are parsed one per
      turn of the event loop (`pace`), so the open sessions' messages are read between them;
    - a WebSocket's kernel send buffer autotunes to megabytes, so a client that stops reading keeps its
      windows forecast for minutes: here it is `ws_send_buffer_bytes`, and the slot's in-flight limit
      drops that client's windows before inference once it is full (docs/PROTOCOL.md §1.6)."""

    header_timeout_s = 10.0
    max_header_bytes = 16384
    ws_send_buffer_bytes = 0
    admission: ConnectionRate | None = None
    pace: OnePerTurn  # the server's one (bounded_protocol): first requests parsed one per turn of the event loop
    metrics: Metrics | None = None
    refused_by_rate = None  # the metrics' kneecast_connections_refused_total{reason="rate"}
    refusal: bytes | None = None  # the 429 of a refused connection, until its request's first bytes arrive

    def __init__(self, **protocol_args) -> None:
        # uvicorn's own state (a parser, loggers, its connection set, the socket's addresses) is built in
        # connection_made, for admitted connections only: a flood's refusals arrive in bursts, and each
        # one's cost is a wait for every healthy message read in the same turn of the event loop.
        self.protocol_args = protocol_args

    def connection_made(self, transport) -> None:
        if self.admission is not None and not self.admitted(transport):
            return
        super().__init__(**self.protocol_args)
        super().connection_made(transport)
        self.header_bytes, self.header_timer = 0, None
        self.waits_for_turn, self.unparsed = True, b""
        self.expect_headers()

    def admitted(self, transport) -> bool:
        """False after refusing a connection from an address over its budget: its 429 goes out when the
        request starts to arrive, unparsed, and the socket closes at the client's EOF."""
        peer = transport.get_extra_info("peername")
        if not isinstance(peer, tuple):  # a Unix socket: no address to budget
            return True
        address = peer[0]
        if self.admission.allow(address, time.monotonic()):
            return True
        body = (f"more than {self.admission.rate_per_s:g} new connections per second (bursts of {self.admission.burst}) "
                f"from {address}; retry later").encode()  # fmt: skip
        head = b"retry-after: %d\r\ncontent-type: text/plain; charset=utf-8\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
        # Never in uvicorn's connection set, a refused socket does not count against max_connections.
        self.transport, self.refusal = transport, STATUS_LINE[429] + head % (self.admission.retry_after_s(address), len(body)) + body
        self.linger_timer = asyncio.get_running_loop().call_later(REFUSED_LINGER_S, transport.close)
        self.refused_by_rate.inc()
        return False

    def data_received(self, data: bytes) -> None:
        if self.refusal is None:
            if self.waits_for_turn:
                self.waits_for_turn = False
                if not self.pace.take(self):
                    self.unparsed = data
                    self.transport.pause_reading()
                    return
            return super().data_received(data)
        # Answered after the request is sent, not before: a 429 and EOF that reach a client still
        # sending its handshake break websockets' client on uvloop (an AssertionError, not InvalidStatus).
        # Half-close and drop the rest: closing with the request unread would send a reset that can
        # destroy the 429 before it is read.
        if self.refusal:
            self.transport.write(self.refusal)
            self.transport.write_eof()
            self.refusal = b""  # answered; later bytes are dropped

    @property
    def closed(self) -> bool:
        return self.transport.is_closing()

    def resume(self) -> None:
        """Its turn (OnePerTurn): parse the first bytes it was paused with, and read on."""
        data, self.unparsed = self.unparsed, b""
        self.transport.resume_reading()
        super().data_received(data)

    def eof_received(self) -> bool | None:
        if self.refusal is not None:
            self.transport.close()
            return None
        return super().eof_received()

    def expect_headers(self) -> None:
        if self.header_timer is None:
            self.header_timer = self.loop.call_later(self.header_timeout_s, self.headers_too_slow)

    def headers_done(self) -> None:
        if self.header_timer is not None:
            self.header_timer.cancel()
            self.header_timer = None

    def headers_too_slow(self) -> None:
        self.header_timer = None
        if not self.transport.is_closing():
            self.transport.close()

    def count_header_bytes(self, size: int) -> None:
        self.header_bytes += size
        if self.header_bytes > self.max_header_bytes:
            raise HeadersTooLarge  # httptools stops parsing; uvicorn then calls send_400_response

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self.header_bytes = 0
        self.expect_headers()

    def on_url(self, url: bytes) -> None:
        self.count_header_bytes(len(url))
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self.count_header_bytes(len(name) + len(value) + 4)  # "name: value\r\n"
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self.headers_done()  # before a WebSocket upgrade hands the socket over
        super().on_headers_complete()

    def handle_websocket_upgrade(self) -> None:
        sock = self.transport.get_extra_info("socket")
        if self.ws_send_buffer_bytes and sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.ws_send_buffer_bytes)
        super().handle_websocket_upgrade()

    def send_400_response(self, msg: str) -> None:
        if self.header_bytes <= self.max_header_bytes:
            return super().send_400_response(msg)
        body = f"request line and headers over {self.max_header_bytes} bytes".encode()
        head = b"content-type: text/plain; charset=utf-8\r\ncontent-length: %d\r\nconnection: close\r\n\r\n" % len(body)
        self.transport.write(STATUS_LINE[431] + head + body)
        self.transport.close()

    def connection_lost(self, exc) -> None:
        if self.refusal is not None:
            self.linger_timer.cancel()
            return
        self.headers_done()
        super().connection_lost(exc)


class KneecastWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's WebSocket protocol, plus:
    - how far behind the client reads, for the session's slot (service.slots): the age of the keepalive
      ping it has not answered yet, since a ping waits behind every message sent before it;
    - a count of the messages refused over `max_message_bytes`: websockets refuses them from the frame
      header, unread, and closes with 1009 and a reason that gives the size and the limit
      (docs/PROTOCOL.md §3), so the app never sees them."""

    metrics: Metrics | None = None

    def handle_connect(self, event) -> None:
        super().handle_connect(event)
        if (scope := getattr(self, "scope", None)) is not None:  # none when the upgrade was refused
            scope["extensions"][CLIENT_LAG_EXTENSION] = self.client_lag_s

    def client_lag_s(self) -> float:
        return self.loop.time() - self.ping_sent_at if self.pending_ping_payload is not None else 0.0

    def handle_parser_exception(self) -> None:
        if isinstance(self.conn.parser_exc, PayloadTooBig):
            self.metrics.error("message_too_large")
        super().handle_parser_exception()


def bounded_protocol(settings: Settings, metrics: Metrics) -> type[BoundedHttpProtocol]:
    """The protocol class with this server's limits (uvicorn builds one instance per connection)."""
    limits = {
        "header_timeout_s": settings.header_timeout_s, "max_header_bytes": settings.max_header_bytes,
        "ws_send_buffer_bytes": settings.ws_send_buffer_bytes, "metrics": metrics,
        "admission": ConnectionRate(settings.max_connection_rate, settings.connection_burst) if settings.max_connection_rate else None,
        "pace": OnePerTurn(),
        "refused_by_rate": metrics.connections_refused.labels("rate"),
    }  # fmt: skip
    return type("BoundedHttpProtocol", (BoundedHttpProtocol,), limits)


def build_server(settings: Settings, log_level: str = "info") -> GracefulServer:
    """The configured server around its loaded, verified models; raises ModelArtifactError on a bad one."""
    app = create_app(settings)
    metrics = app.state.runtime.metrics
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=log_level, lifespan="on",
        http=bounded_protocol(settings, metrics),
        ws=type("KneecastWebSocketProtocol", (KneecastWebSocketProtocol,), {"metrics": metrics}),
        ws_max_size=settings.max_message_bytes,
        ws_per_message_deflate=False,  # compressing 1 kHz frames costs more CPU than it saves on a LAN
        ws_ping_interval=settings.ws_ping_interval_s, ws_ping_timeout=settings.ws_ping_timeout_s,
        timeout_keep_alive=settings.keep_alive_timeout_s, limit_concurrency=settings.max_connections,
        timeout_graceful_shutdown=settings.shutdown_grace_s + 5,
    )  # fmt: skip
    return GracefulServer(config, app.state.runtime)
