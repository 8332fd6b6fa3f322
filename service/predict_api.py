"""`POST /predict` (docs/PROTOCOL.md §2): B raw windows in one request, JSON or float32 octet-stream."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from kneecast.protocol import BatchInterval, ErrorDetails, Latency, PredictRequest, PredictResponse, ProtocolError

from .bodies import OCTET, body_limit, read_body
from .openapi import refusals, request_body
from .runtime import ModelRuntime, Runtime
from .tensors import windows_from_bytes, windows_from_json

router = APIRouter(tags=["batch"])
PREDICT_BODY = request_body(PredictRequest, **{OCTET: {"type": "string", "format": "binary"}})
PREDICT_REFUSALS = refusals(ErrorDetails, {
    404: "unknown_model: the model (or version) named is not served, or none is named and the server has no default",
    413: "batch_too_large: more windows than the server's predict_max_batch, or a body over what that many need",
    415: "unsupported_media_type: a body neither application/json nor application/octet-stream",
    422: "a malformed body, or windows that do not fit the model (detail[].type is the error code)",
})  # fmt: skip


def detail_response(status: int, details: list[dict]) -> JSONResponse:
    """FastAPI's error shape: {"detail": [{"loc", "msg", "type"}]}."""
    return JSONResponse({"detail": details}, status)


def render(error: ProtocolError) -> JSONResponse:
    return detail_response(error.http_status, [{"loc": ["body", *(error.loc or [])], "msg": error.message, "type": error.code}])


async def read_windows(request: Request, served: ModelRuntime, max_batch: int):
    """The request's (windows [B, seq_len, N], horizons_ms, trajectory, interval coverages); ProtocolError or
    pydantic's ValidationError."""
    content_type = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    if content_type not in (OCTET, "application/json"):
        raise ProtocolError("unsupported_media_type", f"content type {content_type!r}: use application/json or {OCTET}")
    body = await read_body(request, body_limit(served, max_batch, content_type))
    if content_type == OCTET:
        shape = request.query_params.get("shape") or request.headers.get("x-shape")
        windows = windows_from_bytes(body, shape, served.model, max_batch)
        trajectory = request.query_params.get("trajectory") == "true"
        return windows, query_numbers(request, "horizons_ms"), trajectory, query_numbers(request, "intervals")
    parsed = PredictRequest.model_validate_json(body)
    return windows_from_json(parsed.windows, served.model, max_batch), parsed.horizons_ms, parsed.trajectory, parsed.intervals


def query_numbers(request: Request, name: str) -> list[float] | None:
    text = request.query_params.get(name)
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise ProtocolError("invalid_message", f"{name}={text!r} is not a comma-separated list of numbers", loc=[name]) from None


@router.post("/predict", response_model=PredictResponse, openapi_extra=PREDICT_BODY, responses=PREDICT_REFUSALS)
async def predict(request: Request, model: str | None = None, version: int | None = None):
    """Forecast B raw windows [B, seq_len, channels]: JSON, or float32 octet-stream with ?shape=B,T,C.
    `?model=NAME[&version=V]` picks a served model (default: the server's default model)."""
    rt: Runtime = request.app.state.runtime
    began, served = time.perf_counter(), None
    try:
        served = rt.pick(model, version)
        windows, horizons, trajectory, coverages = await read_windows(request, served, rt.settings.predict_max_batch)
        horizons_ms, index = served.horizon_indices(horizons)
        half_widths = served.interval_half_widths(coverages, index)  # [coverages, horizons]
    except ProtocolError as error:
        (served.metrics if served else rt.metrics).error(error.code)
        return render(error)
    except ValidationError as error:
        served.metrics.error("invalid_message")
        return detail_response(422, [{"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]} for e in error.errors()[:20]])
    item = await served.infer(windows)
    m = served.model
    forecast = item.outputs[:, index]
    intervals = [BatchInterval(coverage=c, lower_deg=(forecast - half).tolist(), upper_deg=(forecast + half).tolist())
                 for c, half in zip(coverages, half_widths)] if coverages else None  # fmt: skip
    return PredictResponse(
        model=m.name, version=m.version, variant=m.variant, horizons_ms=horizons_ms, intervals=intervals,
        predictions=forecast.tolist(), trajectory=item.outputs.tolist() if trajectory else None,
        latency_ms=Latency(queue=item.queue_s * 1e3, inference=item.inference_s * 1e3, total=(time.perf_counter() - began) * 1e3),
    ).model_dump(exclude_none=True)  # fmt: skip
