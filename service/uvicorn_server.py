"""The uvicorn server around the app, with kneecast's graceful shutdown."""

from __future__ import annotations

import uvicorn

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


def build_server(settings: Settings, log_level: str = "info") -> GracefulServer:
    """The configured server around its loaded, verified models; raises ModelArtifactError on a bad one."""
    app = create_app(settings)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=log_level, lifespan="on",
        ws_max_size=4 * settings.max_message_bytes,  # the hard ceiling; sessions send message_too_large below it
        ws_per_message_deflate=False,  # compressing 1 kHz frames costs more CPU than it saves on a LAN
        timeout_graceful_shutdown=settings.shutdown_grace_s + 5,
    )  # fmt: skip
    return GracefulServer(config, app.state.runtime)
