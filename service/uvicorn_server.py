"""The uvicorn server around the app, with kneecast's graceful shutdown and transport limits."""

from __future__ import annotations

import uvicorn
from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

from .app import create_app
from .runtime import Runtime
from .settings import Settings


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


class HeadersTooLarge(Exception):
    pass


class BoundedHttpProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with the two request limits it lacks: it waits forever for a request
    that never completes (a slow loris, a half-open socket) and takes headers of any size. Here a request
    line and headers must be complete within `header_timeout_s` of their first byte (of the connection's
    opening, for its first request) and within `max_header_bytes`, else the connection is dropped (431)."""

    header_timeout_s = 10.0
    max_header_bytes = 16384

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self.header_bytes, self.header_timer = 0, None
        self.expect_headers()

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

    def send_400_response(self, msg: str) -> None:
        if self.header_bytes <= self.max_header_bytes:
            return super().send_400_response(msg)
        body = f"request line and headers over {self.max_header_bytes} bytes".encode()
        head = b"content-type: text/plain; charset=utf-8\r\ncontent-length: %d\r\nconnection: close\r\n\r\n" % len(body)
        self.transport.write(STATUS_LINE[431] + head + body)
        self.transport.close()

    def connection_lost(self, exc) -> None:
        self.headers_done()
        super().connection_lost(exc)


def bounded_protocol(settings: Settings) -> type[BoundedHttpProtocol]:
    """The protocol class with this server's limits (uvicorn builds one instance per connection)."""
    limits = {"header_timeout_s": settings.header_timeout_s, "max_header_bytes": settings.max_header_bytes}
    return type("BoundedHttpProtocol", (BoundedHttpProtocol,), limits)


def build_server(settings: Settings, log_level: str = "info") -> GracefulServer:
    """The configured server around its loaded, verified models; raises ModelArtifactError on a bad one."""
    app = create_app(settings)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=log_level, lifespan="on",
        http=bounded_protocol(settings),
        ws_max_size=4 * settings.max_message_bytes,  # the hard ceiling; sessions send message_too_large below it
        ws_per_message_deflate=False,  # compressing 1 kHz frames costs more CPU than it saves on a LAN
        ws_ping_interval=settings.ws_ping_interval_s, ws_ping_timeout=settings.ws_ping_timeout_s,
        timeout_keep_alive=settings.keep_alive_timeout_s, limit_concurrency=settings.max_connections,
        timeout_graceful_shutdown=settings.shutdown_grace_s + 5,
    )  # fmt: skip
    return GracefulServer(config, app.state.runtime)
