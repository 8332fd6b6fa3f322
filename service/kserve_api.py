"""Open Inference Protocol (KServe v2, docs/PROTOCOL.md §3): server and model metadata, readiness, infer.

Errors are the protocol's codes rendered the KServe way: 400 `{"error": ...}`, 404 for an unknown model.
v1.2: a model whose manifest calibrated intervals also lists, per coverage c, the outputs
`lower_deg_<c>` and `upper_deg_<c>` [B, pred_len] (e.g. `lower_deg_0.9`); a request names the outputs
it wants in `outputs` (the v2 way), and gets the forecast alone without it.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import numpy as np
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
    return V2ServerMetadata(name="kneecast", version=package_version(), extensions=["model_repository"])


# Each route comes twice, with and without /versions/{model_version}: one function per path, so the
# unversioned path's document has no `model_version` query parameter it would ignore.


def interval_outputs(served: ModelRuntime) -> dict[str, tuple[float, int]]:
    """The interval outputs the model offers: name -> (coverage, -1 lower / +1 upper)."""
    intervals = served.model.manifest.intervals
    return {f"{side}_deg_{c}": (float(c), sign) for c in (intervals.half_width_deg if intervals else {})
            for side, sign in (("lower", -1), ("upper", 1))}  # fmt: skip


def metadata(rt: Runtime, name: str, model_version: str | None) -> V2ModelMetadata | JSONResponse:
    try:
        served = pick(rt, name, model_version)
    except ProtocolError as error:
        return render(rt, None, error)
    m = served.model
    return V2ModelMetadata(
        name=m.name, versions=[str(s.model.version) for s in rt.models if s.model.name == m.name], platform="onnxruntime_onnx",
        inputs=[V2TensorMeta(name=m.input_name, datatype="FP32", shape=[-1, m.seq_len, m.n_channels])],
        outputs=[V2TensorMeta(name=n, datatype="FP32", shape=[-1, m.pred_len]) for n in [m.output_name, *interval_outputs(served)]],
    )  # fmt: skip


def requested_outputs(served: ModelRuntime, req: V2InferRequest) -> list[tuple[str, float | None, int]]:
    """(name, coverage, side) of each output the request names, in its order; the forecast alone when it
    names none. An output the model does not offer is refused, naming those it does."""
    offered = {served.model.output_name: (None, 0), **interval_outputs(served)}
    names = [o.get("name") for o in req.outputs] if req.outputs else [served.model.output_name]
    unknown = [n for n in names if n not in offered]
    if unknown:
        raise ProtocolError("unsupported_interval" if any(str(n).startswith(("lower_deg_", "upper_deg_")) for n in unknown) else "invalid_message",
                            f"outputs {unknown}: {served.model.name} offers {', '.join(offered)}")  # fmt: skip
    return [(n, *offered[n]) for n in names]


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
        wanted = requested_outputs(served, req)
        columns = np.arange(served.model.pred_len)
        half = {c: served.interval_half_widths([c], columns)[0] for _, c, _ in wanted if c is not None}
    except ProtocolError as error:
        return render(rt, served, error)
    item = await served.infer(windows)
    m = served.model
    tensors = [item.outputs if c is None else item.outputs + side * half[c] for _, c, side in wanted]
    return V2InferResponse(
        model_name=m.name, model_version=str(m.version), id=req.id,
        outputs=[V2Tensor(name=n, shape=[len(t), m.pred_len], datatype="FP32", data=t.reshape(-1).tolist()) for (n, _, _), t in zip(wanted, tensors)],
    ).model_dump(exclude_none=True)  # fmt: skip


@router.post("/v2/models/{name}/infer", response_model=V2InferResponse, openapi_extra=V2_BODY, responses=INFER_REFUSALS)
async def infer(request: Request, name: str):
    """KServe v2 inference: one FP32 input [B, seq_len, channels] -> all pred_len steps [B, pred_len]."""
    return await inference(request, name, None)


@router.post("/v2/models/{name}/versions/{model_version}/infer", response_model=V2InferResponse, openapi_extra=V2_BODY, responses=INFER_REFUSALS)
async def infer_version(request: Request, name: str, model_version: str):
    """KServe v2 inference on one version of the model."""
    return await inference(request, name, model_version)
