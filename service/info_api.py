"""What the server serves and how it is doing: `/v1/models`, `/metrics`, health, and the `/v1/stream` note."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from kneecast.protocol import DetailMessage, ModelList, ServedModel, V2Live, V2Ready

from .runtime import Runtime

router = APIRouter()
health_router = APIRouter(tags=["kserve-v2"])  # public even when a bearer token is set (service.auth)
NOT_READY = {503: {"model": V2Ready, "description": "warming up (the port opens when warm) or draining for a shutdown"}}


@router.get(
    "/v1/stream", tags=["streaming"], status_code=426, response_model=DetailMessage,
    response_description="Upgrade Required: a plain GET always gets this",
    responses={101: {"description": "Switching Protocols: the WebSocket handshake (docs/PROTOCOL.md §1)"}},
)  # fmt: skip
async def stream_doc():
    """WebSocket only: open `ws://HOST:PORT/v1/stream` (docs/PROTOCOL.md §1). A plain GET gets 426."""
    return JSONResponse({"detail": "/v1/stream is a WebSocket endpoint; see docs/PROTOCOL.md"}, 426, headers={"Upgrade": "websocket"})


@router.get("/v1/models", response_model=ModelList, tags=["models"])
async def list_models(request: Request):
    """Every served model with its manifest."""
    rt: Runtime = request.app.state.runtime
    return ModelList(
        models=[
            ServedModel(name=m.name, version=m.version, variant=m.variant, ready=rt.model_ready(s),
                        runtime=m.choice.record() if m.choice else None, manifest=m.document())
            for s in rt.models
            for m in [s.model]
        ]
    )


@router.get("/metrics", tags=["monitoring"], response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
async def metrics(request: Request):
    """Prometheus text format (README "Monitoring"), every model's series labelled `model` and `version`."""
    return Response(generate_latest(request.app.state.runtime.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@health_router.get("/v2/health/live", response_model=V2Live)
async def live():
    return V2Live(live=True)


@health_router.get("/v2/health/ready", response_model=V2Ready, responses=NOT_READY)
async def ready(request: Request):
    is_ready = request.app.state.runtime.ready
    return JSONResponse({"ready": is_ready}, 200 if is_ready else 503)
