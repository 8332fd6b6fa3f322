"""The KServe v2 / Triton model repository extension (docs/PROTOCOL.md §3, docs/serving.md "Changing
models while serving"): `POST /v2/repository/index`, `.../models/{name}/load` and `.../unload`.

The index always answers; load and unload need `--model-control explicit` or `poll`. Refusals are
the protocol's codes rendered the KServe way, `{"error": ...}` with the code's status.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ValidationError

from kneecast.protocol import ProtocolError, RepositoryIndexRequest, RepositoryModel, RepositoryRequest, V2Error

from .bodies import read_body
from .openapi import inline_defs, refusals
from .runtime import Runtime

router = APIRouter(tags=["kserve-v2"])
MAX_BODY = 4096  # the bodies are a flag or a version number
CHANGE_REFUSALS = refusals(V2Error, {
    400: "a malformed body",
    403: "model_control_disabled: the server was started with --model-control none",
    404: "unknown_model: no such model or version (in the repository for load, served for unload)",
    409: "model_load_failed (the version failed verification; what was served still is), last_served_version (load "
         "another version before unloading this one) or model_busy (loading or unloading already)",
    413: "batch_too_large: a body over 4096 bytes",
})  # fmt: skip


def optional_body(model: type[BaseModel]) -> dict:
    return {"requestBody": {"required": False, "content": {"application/json": {"schema": inline_defs(model.model_json_schema())}}}}


async def parse(request: Request, model: type[BaseModel]):
    """The optional JSON body as `model` (its defaults when empty); invalid_message names the field."""
    body = await read_body(request, MAX_BODY)
    if not body.strip():
        return model()
    try:
        return model.model_validate_json(body)
    except ValidationError as error:
        first = error.errors(include_url=False)[0]
        where = ".".join(str(part) for part in first["loc"]) or "body"
        raise ProtocolError("invalid_message", f"{where}: {first['msg']}") from None


def refuse(rt: Runtime, error: ProtocolError) -> JSONResponse:
    rt.metrics.error(error.code)
    return JSONResponse({"error": error.message}, 400 if error.http_status == 422 else error.http_status)  # malformed: 400, the v2 way


@router.post("/v2/repository/index", response_model=list[RepositoryModel], openapi_extra=optional_body(RepositoryIndexRequest),
             responses=refusals(V2Error, {400: "a malformed body", 413: "batch_too_large: a body over 4096 bytes"}))
async def repository_index(request: Request):
    """Every model version in the repository and every one served, with its state: READY, LOADING,
    UNLOADING, or UNAVAILABLE with the reason (not loaded, unloaded, or the failed load's error)."""
    rt: Runtime = request.app.state.runtime
    try:
        body = await parse(request, RepositoryIndexRequest)
    except ProtocolError as error:
        return refuse(rt, error)
    return rt.index(ready_only=body.ready)


@router.post("/v2/repository/models/{name}/load", response_model=RepositoryModel, openapi_extra=optional_body(RepositoryRequest),
             responses=CHANGE_REFUSALS)
async def repository_load(request: Request, name: str):
    """Load `parameters.version` (default: the repository's highest) of `name`, verified, warmed up and
    served: new sessions that pin no version take it, pinned ones keep theirs."""
    rt: Runtime = request.app.state.runtime
    try:
        body = await parse(request, RepositoryRequest)
        served = await rt.load(name, body.parameters.version)
    except ProtocolError as error:
        return refuse(rt, error)
    return RepositoryModel(name=served.model.name, version=str(served.model.version), state="READY")


@router.post("/v2/repository/models/{name}/unload", response_model=list[RepositoryModel], openapi_extra=optional_body(RepositoryRequest),
             responses=CHANGE_REFUSALS)
async def repository_unload(request: Request, name: str):
    """Unload `parameters.version` of `name` (default: every served version): its sessions get their
    forecasts in flight, then close 1001, as at a shutdown; its metric series go."""
    rt: Runtime = request.app.state.runtime
    try:
        body = await parse(request, RepositoryRequest)
        gone = await rt.unload(name, body.parameters.version)
    except ProtocolError as error:
        return refuse(rt, error)
    return [RepositoryModel(name=s.model.name, version=str(s.model.version), state="UNAVAILABLE", reason="unloaded") for s in gone]
