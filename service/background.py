"""The real server (uvicorn + the app + graceful shutdown) in a background thread on a free port.

For tests and in-process tools: `with BackgroundServer(Settings(...)) as server: server.url`.
The same `build_server` as `kneecast serve`, so what is tested is what runs.
"""

from __future__ import annotations

import socket
import threading
import time

from .uvicorn_server import build_server
from .settings import Settings


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class BackgroundServer:
    def __init__(self, settings: Settings | None = None, start_timeout_s: float = 60.0, **overrides):
        settings = settings or Settings()
        update = {"host": "127.0.0.1", "port": free_port(), **overrides}
        self.settings = settings.model_copy(update=update)
        self.server = build_server(self.settings, log_level="warning")
        self.runtime = self.server.runtime
        self.start_timeout_s = start_timeout_s
        self.thread = threading.Thread(target=self.server.run, name="kneecast-background-server", daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.settings.host}:{self.settings.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.settings.host}:{self.settings.port}/v1/stream"

    def start(self) -> "BackgroundServer":
        self.thread.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"kneecast server on {self.url} did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)

    def __enter__(self) -> "BackgroundServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
