"""The FastAPI app: the Runtime plus one router per API (predict, KServe v2, info) and the WebSocket route."""

from __future__ import annotations

import asyncio
import gc
from contextlib import asynccontextmanager

from fastapi import FastAPI

from . import info_api, kserve_api, predict_api, repository_api, sessions_api, ui_api
from .auth import HttpMiddleware, documented_guard
from .repository import LoadedModel
from .runtime import Runtime, load_models
from .settings import Settings
from .stream import stream_endpoint


@asynccontextmanager
async def lifespan(app: FastAPI):
    runtime: Runtime = app.state.runtime
    await asyncio.to_thread(runtime.startup)  # warm-up: the port opens only when every model is warm
    # Everything allocated so far (modules, routes, models) lives as long as the process: frozen, a full
    # collection no longer walks it (37 ms of the event loop in a chaos run, 8 ms frozen: docs/deploy.md).
    gc.collect()
    gc.freeze()
    poll = asyncio.create_task(runtime.poll_repository()) if runtime.settings.model_control == "poll" else None
    yield
    if poll is not None:
        poll.cancel()
    await runtime.drain()  # a no-op when the server already drained (uvicorn_server.GracefulServer)
    await asyncio.to_thread(runtime.stop)


def create_app(settings: Settings | None = None, models: list[LoadedModel] | None = None) -> FastAPI:
    """The service app. Loading the models here (when not given) raises ModelArtifactError on a bad one."""
    settings = settings or Settings()
    runtime = Runtime(settings, models or load_models(settings))
    app = FastAPI(
        title="kneecast",
        version=kserve_api.package_version(),
        summary="Real-time knee-angle forecasting: WebSocket streaming (/v1/stream), batch /predict, KServe v2.",
        description="The WebSocket protocol of `/v1/stream` is specified in docs/PROTOCOL.md.",
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    guarded = [api.router for api in (predict_api, info_api, kserve_api, repository_api, sessions_api, ui_api)]
    for router in guarded:
        app.include_router(router, **documented_guard(settings.auth_token))
    app.include_router(info_api.health_router)  # public: probes carry no token
    app.add_api_websocket_route("/v1/stream", stream_endpoint)
    ui_api.mount(app)
    # this FastAPI wraps included routers, so the middleware matches against their own routes
    routes = [route for router in (*guarded, info_api.health_router) for route in router.routes]
    app.add_middleware(HttpMiddleware, runtime=runtime, routes=[*routes, *app.routes])
    return app
