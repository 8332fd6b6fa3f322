"""Open Inference Protocol (KServe v2, docs/PROTOCOL.md §3): server and model metadata, readiness, infer.

Errors are the protocol's codes rendered the KServe way: 400 `{"error": ...}`, 404 for an unknown model.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from kneecast.protocol import (
    ProtocolError, V2Error, V2InferRequest, V2InferResponse, V2ModelMetadata, V2ModelReady, V2ServerMetadata, V2Tensor, V2TensorMeta,
)  # fmt: skip

from .bodies import body_limit, read_body
from .openapi import refusals, request_body
from .runtime import ModelRuntime, Runtime
from .tensors import windows_from_v2

router = APIRouter(tags=["kserve-v2"])
V2_BODY = request_body(V2InferRequest)
NOT_SERVED = refusals(V2Error, {404: "unknown_model: the model, or that version of it, is not served"})
INFER_REFUSALS = NOT_SERVED | refusals(V2Error, {400: "a malformed body, or an input that does not fit the model"})
NOT_READY = {503: {"model": V2ModelReady, "description": "the model is warming up, or the server is draining"}}


def package_version() -> str:
    try:
        return version("kneecast")
    except PackageNotFoundError:
        return "0+unknown"


def render(rt: Runtime, served: ModelRuntime | None, error: ProtocolError) -> JSONResponse:
    (served.metrics if served else rt.metrics).error(error.code)
    return JSONResponse({"error": error.message}, 404 if error.http_status == 404 else 400)


def pick(rt: Runtime, name: str, model_version: str | None) -> ModelRuntime:
    """The served model at a path's name and version text; unknown_model when it is not served."""
    if model_version is not None and not (model_version.isascii() and model_version.isdigit()):
        raise ProtocolError("unknown_model", f"model {name!r} version {model_version!r} is not served; this server serves {rt.served()}")
    return rt.pick(name, None if model_version is None else int(model_version))


@router.get("/v2", response_model=V2ServerMetadata)
async def server_metadata():
    return V2ServerMetadata(name="kneecast", version=package_version(), extensions=[])


# Each route comes twice, with and without /versions/{model_version}: one function per path, so the
# unversioned path's document has no `model_version` query parameter it would ignore.


def metadata(rt: Runtime, name: str, model_version: str | None) -> V2ModelMetadata | JSONResponse:
    try:
        m = pick(rt, name, model_version).model
    except ProtocolError as error:
        return render(rt, None, error)
    return V2ModelMetadata(
        name=m.name, versions=[str(s.model.version) for s in rt.models if s.model.name == m.name], platform="onnxruntime_onnx",
        inputs=[V2TensorMeta(name=m.input_name, datatype="FP32", shape=[-1, m.seq_len, m.n_channels])],
        outputs=[V2TensorMeta(name=m.output_name, datatype="FP32", shape=[-1, m.pred_len])],
    )  # fmt: skip


@router.get("/v2/models/{name}", response_model=V2ModelMetadata, responses=NOT_SERVED)
async def model_metadata(request: Request, name: str):
    return metadata(request.app.state.runtime, name, None)


@router.get("/v2/models/{name}/versions/{model_version}", response_model=V2ModelMetadata, responses=NOT_SERVED)
async def model_version_metadata(request: Request, name: str, model_version: str):
    return metadata(request.app.state.runtime, name, model_version)


def readiness(rt: Runtime, name: str, model_version: str | None) -> JSONResponse:
    try:
        served = pick(rt, name, model_version)
    except ProtocolError as error:
        return render(rt, None, error)
    ready = rt.model_ready(served)
    return JSONResponse({"name": name, "ready": ready}, 200 if ready else 503)


@router.get("/v2/models/{name}/ready", response_model=V2ModelReady, responses=NOT_SERVED | NOT_READY)
async def model_ready(request: Request, name: str):
    return readiness(request.app.state.runtime, name, None)


@router.get("/v2/models/{name}/versions/{model_version}/ready", response_model=V2ModelReady, responses=NOT_SERVED | NOT_READY)
async def model_version_ready(request: Request, name: str, model_version: str):
    return readiness(request.app.state.runtime, name, model_version)


async def inference(request: Request, name: str, model_version: str | None):
    """The one infer path behind both routes; the body is read here so refusals are KServe's 400s."""
    rt: Runtime = request.app.state.runtime
    served = None
    try:
        served = pick(rt, name, model_version)
        try:
            body = await read_body(request, body_limit(served, rt.settings.predict_max_batch, "application/json"))
            req = V2InferRequest.model_validate_json(body)
        except ValidationError as error:
            first = error.errors()[0]
            raise ProtocolError("invalid_message", f"{'.'.join(map(str, first['loc']))}: {first['msg']}") from None
        windows = windows_from_v2(req.inputs[0], served.model, rt.settings.predict_max_batch)
    except ProtocolError as error:
        return render(rt, served, error)
    item = await served.infer(windows)
    m = served.model
    return V2InferResponse(
        model_name=m.name, model_version=str(m.version), id=req.id,
        outputs=[V2Tensor(name=m.output_name, shape=[len(item.outputs), m.pred_len], datatype="FP32", data=item.outputs.reshape(-1).tolist())],
    ).model_dump(exclude_none=True)  # fmt: skip


@router.post("/v2/models/{name}/infer", response_model=V2InferResponse, openapi_extra=V2_BODY, responses=INFER_REFUSALS)
async def infer(request: Request, name: str):
    """KServe v2 inference: one FP32 input [B, seq_len, channels] -> all pred_len steps [B, pred_len]."""
    return await inference(request, name, None)


@router.post("/v2/models/{name}/versions/{model_version}/infer", response_model=V2InferResponse, openapi_extra=V2_BODY, responses=INFER_REFUSALS)
async def infer_version(request: Request, name: str, model_version: str):
    """KServe v2 inference on one version of the model."""
    return await inference(request, name, model_version)
