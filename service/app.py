"""The FastAPI app: thin routes over the Runtime (docs/PROTOCOL.md §2-5); streaming lives in stream.py."""

from __future__ import annotations

import asyncio
import math
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version

import numpy as np
from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError
from starlette.datastructures import Headers
from starlette.routing import Match

from .engine import load_model
from .protocol import (
    Latency, ModelList, PredictRequest, PredictResponse, ProtocolError, ServedModel, V2InferRequest, V2InferResponse,
    V2ModelMetadata, V2Tensor, V2TensorMeta,
)  # fmt: skip
from .repository import LoadedModel
from .runtime import Runtime
from .settings import Settings
from .stream import bearer_ok, stream_endpoint

HEALTH_PATHS = frozenset({"/v2/health/live", "/v2/health/ready"})
router = APIRouter()


def package_version() -> str:
    try:
        return version("kneecast")
    except PackageNotFoundError:
        return "0+unknown"


def runtime_of(request: Request) -> Runtime:
    return request.app.state.runtime


class HttpMiddleware:
    """Bearer-token check (every HTTP route but health) and the HTTP request counter, in one pass."""

    def __init__(self, app, runtime: Runtime, routes: list):
        self.app, self.runtime, self.routes = app, runtime, routes

    def route_of(self, scope) -> str:
        """The route template (bounded label values); denied requests never reach the router, so match here."""
        route = scope.get("route") or next((r for r in self.routes if r.matches(scope)[0] == Match.FULL), None)
        return getattr(route, "path", "unmatched")

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        status = 500

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        token = self.runtime.settings.auth_token
        try:
            if token and scope["path"] not in HEALTH_PATHS and not bearer_ok(Headers(scope=scope), token):
                denied = JSONResponse({"detail": "missing or wrong bearer token"}, 401, headers={"WWW-Authenticate": "Bearer"})
                await denied(scope, receive, send_status)
            else:
                await self.app(scope, receive, send_status)
        finally:
            metrics = self.runtime.metrics
            metrics.http.labels(metrics.model, self.route_of(scope), scope["method"], str(status)).inc()


# --- errors in the shapes the protocol promises -------------------------------------------------


def predict_error(rt: Runtime, status: int, code: str, msg: str, loc: list | None = None) -> JSONResponse:
    rt.metrics.error(code)
    return JSONResponse({"detail": [{"loc": ["body", *(loc or [])], "msg": msg, "type": code}]}, status)


class RequestProblem(Exception):
    def __init__(self, status: int, code: str, msg: str, loc: list | None = None):
        super().__init__(msg)
        self.status, self.code, self.msg, self.loc = status, code, msg, loc


def windows_array(rt: Runtime, windows: list) -> np.ndarray:
    """Nested JSON windows -> float32 [B, seq_len, N]; a RequestProblem names the window and index."""
    seq_len, n = rt.model.seq_len, rt.model.n_channels
    check_batch(rt, len(windows))
    try:
        with np.errstate(over="ignore"):  # overflow becomes Inf, refused as non_finite
            array = np.asarray(windows, dtype=np.float32)
    except ValueError:
        array = None
    if array is None or array.shape[1:] != (seq_len, n):
        for i, window in enumerate(windows):
            if len(window) != seq_len:
                raise RequestProblem(422, "wrong_frame_count", f"window {i}: expected {seq_len} frames, got {len(window)}", ["windows", i])
            for j, frame in enumerate(window):
                if len(frame) != n:
                    raise RequestProblem(
                        422, "wrong_channel_count", f"window {i}, frame {j}: expected {n} channel values, got {len(frame)}", ["windows", i, j]
                    )
    return array


def check_batch(rt: Runtime, b: int) -> None:
    if b == 0:
        raise RequestProblem(422, "wrong_window_count", "no windows", ["windows"])
    limit = rt.settings.predict_max_batch
    if b > limit:
        raise RequestProblem(413, "batch_too_large", f"{b} windows in one request, the limit is {limit}", ["windows"])


def check_windows_finite(rt: Runtime, array: np.ndarray) -> None:
    if not np.isfinite(array).all():
        i, j, k = (int(v) for v in np.argwhere(~np.isfinite(array))[0])
        name = rt.model.channel_names[k]
        raise RequestProblem(422, "non_finite", f"window {i}, frame {j}, channel {k} ({name}): value is not finite", ["windows", i, j, k])


def parse_binary(rt: Runtime, request: Request, body: bytes) -> np.ndarray:
    shape_text = request.query_params.get("shape") or request.headers.get("x-shape")
    seq_len, n = rt.model.seq_len, rt.model.n_channels
    want = f"B,{seq_len},{n}"
    if not shape_text:
        raise RequestProblem(422, "bad_shape", f"binary body needs its shape as ?shape={want} or header X-Shape: {want}", ["shape"])
    try:
        shape = tuple(int(v) for v in shape_text.split(","))
    except ValueError:
        shape = ()
    if len(shape) != 3 or shape[1:] != (seq_len, n) or shape[0] < 0:
        raise RequestProblem(422, "bad_shape", f"shape {shape_text!r} is not {want}", ["shape"])
    check_batch(rt, shape[0])
    expected = 4 * shape[0] * seq_len * n
    if len(body) != expected:
        raise RequestProblem(
            422, "wrong_channel_count", f"body is {len(body)} bytes; float32 shape {shape_text} needs {expected}", []
        )
    return np.frombuffer(body, dtype="<f4").reshape(shape)


def query_horizons(request: Request) -> list[float] | None:
    text = request.query_params.get("horizons_ms")
    if text is None:
        return None
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise RequestProblem(422, "invalid_message", f"horizons_ms={text!r} is not a comma-separated list of numbers", ["horizons_ms"]) from None


@dataclass
class Inferred:
    outputs: np.ndarray  # [B, pred_len] degrees
    queue_s: float
    inference_s: float


async def infer(rt: Runtime, windows: np.ndarray) -> Inferred:
    """Run a request's windows in chunks of max_batch, one chunk queued at a time, so a large batch
    request never holds the engine for long: streaming windows get batches in between."""
    windows = np.ascontiguousarray(windows, dtype=np.float32)
    outputs, queue_s, inference_s = [], 0.0, 0.0
    for start in range(0, len(windows), rt.engine.max_batch):
        item = await rt.engine.submit(windows[start : start + rt.engine.max_batch]).future
        outputs.append(item.outputs)
        queue_s += item.queue_s
        inference_s += item.inference_s
    rt.metrics.predict_predictions_m.inc(len(windows))
    return Inferred(outputs[0] if len(outputs) == 1 else np.concatenate(outputs), queue_s, inference_s)


# --- routes -----------------------------------------------------------------------------------------

PREDICT_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": PredictRequest.model_json_schema()},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


@router.post("/predict", response_model=PredictResponse, openapi_extra=PREDICT_BODY, tags=["batch"])
async def predict(request: Request):
    """Forecast B raw windows [B, seq_len, channels]: JSON, or float32 octet-stream with ?shape=B,T,C."""
    rt, began = runtime_of(request), time.perf_counter()
    content_type = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    limit = rt.settings.predict_max_batch * rt.model.seq_len * rt.model.n_channels * 4 * (1 if content_type == "application/octet-stream" else 16)
    try:
        if int(request.headers.get("content-length") or 0) > limit:
            raise RequestProblem(413, "batch_too_large", f"body over {limit} bytes (the /predict batch limit)")
        body = await request.body()
        if content_type == "application/octet-stream":
            windows, horizons, trajectory = parse_binary(rt, request, body), query_horizons(request), request.query_params.get("trajectory") == "true"
        elif content_type == "application/json":
            try:
                req = PredictRequest.model_validate_json(body)
            except ValidationError as error:
                details = [{"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]} for e in error.errors()[:20]]
                rt.metrics.error("invalid_message")
                return JSONResponse({"detail": details}, 422)
            windows, horizons, trajectory = windows_array(rt, req.windows), req.horizons_ms, req.trajectory
        else:
            raise RequestProblem(415, "unsupported_media_type", f"content type {content_type!r}: use application/json or application/octet-stream")
        check_windows_finite(rt, windows)
        try:
            horizons_ms, index = rt.horizon_indices(horizons)
        except ProtocolError as error:
            raise RequestProblem(422, error.code, error.message, ["horizons_ms"]) from None
    except RequestProblem as problem:
        return predict_error(rt, problem.status, problem.code, problem.msg, problem.loc)
    item = await infer(rt, windows)
    return PredictResponse(
        model=rt.model.name, version=rt.model.version, variant=rt.model.variant, horizons_ms=horizons_ms,
        predictions=item.outputs[:, index].tolist(), trajectory=item.outputs.tolist() if trajectory else None,
        latency_ms=Latency(queue=item.queue_s * 1e3, inference=item.inference_s * 1e3, total=(time.perf_counter() - began) * 1e3),
    ).model_dump(exclude_none=True)  # fmt: skip


@router.get("/v1/stream", tags=["streaming"], status_code=426)
async def stream_doc():
    """WebSocket only: open `ws://HOST:PORT/v1/stream` (docs/PROTOCOL.md §1). A plain GET gets 426."""
    return JSONResponse({"detail": "/v1/stream is a WebSocket endpoint; see docs/PROTOCOL.md"}, 426, headers={"Upgrade": "websocket"})


@router.get("/v1/models", response_model=ModelList, tags=["models"])
async def list_models(request: Request):
    """The manifests of the served models."""
    rt = runtime_of(request)
    m = rt.model
    return ModelList(models=[ServedModel(name=m.name, version=m.version, variant=m.variant, ready=rt.ready, manifest=m.document())])


@router.get("/metrics", tags=["monitoring"], response_class=Response)
async def metrics(request: Request):
    """Prometheus text format (README "Monitoring")."""
    return Response(generate_latest(runtime_of(request).metrics.registry), media_type=CONTENT_TYPE_LATEST)


# --- Open Inference Protocol (KServe v2) --------------------------------------------------------------


@router.get("/v2/health/live", tags=["kserve-v2"])
async def live():
    return {"live": True}


@router.get("/v2/health/ready", tags=["kserve-v2"])
async def ready(request: Request):
    is_ready = runtime_of(request).ready
    return JSONResponse({"ready": is_ready}, 200 if is_ready else 503)


@router.get("/v2", tags=["kserve-v2"])
async def server_metadata():
    return {"name": "kneecast", "version": package_version(), "extensions": []}


def v2_model(rt: Runtime, name: str, model_version: str | None) -> LoadedModel:
    if name != rt.model.name or model_version not in (None, str(rt.model.version)):
        at = f" version {model_version}" if model_version else ""
        raise RequestProblem(404, "unknown_model", f"model {name!r}{at} is not served; this server serves {rt.model.name!r} version {rt.model.version}")
    return rt.model


def v2_error(rt: Runtime, problem: RequestProblem) -> JSONResponse:
    rt.metrics.error(problem.code)
    return JSONResponse({"error": problem.msg}, 404 if problem.status == 404 else 400)


@router.get("/v2/models/{name}", response_model=V2ModelMetadata, tags=["kserve-v2"])
@router.get("/v2/models/{name}/versions/{model_version}", response_model=V2ModelMetadata, tags=["kserve-v2"])
async def model_metadata(request: Request, name: str, model_version: str | None = None):
    rt = runtime_of(request)
    try:
        m = v2_model(rt, name, model_version)
    except RequestProblem as problem:
        return v2_error(rt, problem)
    return V2ModelMetadata(
        name=m.name, versions=[str(m.version)], platform="onnxruntime_onnx",
        inputs=[V2TensorMeta(name=m.input_name, datatype="FP32", shape=[-1, m.seq_len, m.n_channels])],
        outputs=[V2TensorMeta(name=m.output_name, datatype="FP32", shape=[-1, m.pred_len])],
    )  # fmt: skip


@router.get("/v2/models/{name}/ready", tags=["kserve-v2"])
async def model_ready(request: Request, name: str):
    rt = runtime_of(request)
    try:
        v2_model(rt, name, None)
    except RequestProblem as problem:
        return v2_error(rt, problem)
    return JSONResponse({"name": name, "ready": rt.ready}, 200 if rt.ready else 503)


V2_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": V2InferRequest.model_json_schema()}}}}


@router.post("/v2/models/{name}/infer", response_model=V2InferResponse, openapi_extra=V2_BODY, tags=["kserve-v2"])
@router.post("/v2/models/{name}/versions/{model_version}/infer", response_model=V2InferResponse, openapi_extra=V2_BODY, tags=["kserve-v2"])
async def v2_infer(request: Request, name: str, model_version: str | None = None):
    """KServe v2 inference: one FP32 input [B, seq_len, channels] -> all pred_len steps [B, pred_len]."""
    rt = runtime_of(request)
    try:
        m = v2_model(rt, name, model_version)
        try:
            req = V2InferRequest.model_validate_json(await request.body())
        except ValidationError as error:
            first = error.errors()[0]
            raise RequestProblem(400, "invalid_message", f"{'.'.join(map(str, first['loc']))}: {first['msg']}") from None
        tensor = req.inputs[0]
        if tensor.name != m.input_name:
            raise RequestProblem(400, "invalid_message", f"input {tensor.name!r}: this model's input is {m.input_name!r}")
        if len(tensor.shape) != 3 or tensor.shape[1:] != [m.seq_len, m.n_channels] or tensor.shape[0] < 0:
            raise RequestProblem(400, "bad_shape", f"input shape {tensor.shape} is not [B, {m.seq_len}, {m.n_channels}]")
        check_batch(rt, tensor.shape[0])
        try:
            flat = np.asarray(tensor.data, dtype=np.float32).reshape(-1)
        except (ValueError, TypeError):
            raise RequestProblem(400, "invalid_message", "input data must be numbers, flat or nested row-major") from None
        if flat.size != math.prod(tensor.shape):
            raise RequestProblem(400, "bad_shape", f"input data has {flat.size} values, shape {tensor.shape} needs {math.prod(tensor.shape)}")
        windows = flat.reshape(tensor.shape)
        check_windows_finite(rt, windows)
    except RequestProblem as problem:
        return v2_error(rt, problem)
    item = await infer(rt, windows)
    return V2InferResponse(
        model_name=m.name, model_version=str(m.version), id=req.id,
        outputs=[V2Tensor(name=m.output_name, shape=[len(item.outputs), m.pred_len], datatype="FP32", data=item.outputs.reshape(-1).tolist())],
    ).model_dump(exclude_none=True)  # fmt: skip


# --- the app ----------------------------------------------------------------------------------------


@asynccontextmanager
async def lifespan(app: FastAPI):
    runtime: Runtime = app.state.runtime
    await asyncio.to_thread(runtime.startup)  # warm-up: the port opens only when the model is warm
    yield
    await runtime.drain()  # a no-op when the server already drained (cli.GracefulServer)
    await asyncio.to_thread(runtime.engine.stop)


def create_app(settings: Settings | None = None, model: LoadedModel | None = None) -> FastAPI:
    """The service app. Loading the model here (when not given) raises ModelArtifactError on a bad one."""
    settings = settings or Settings()
    runtime = Runtime(settings, model or load_model(settings))
    app = FastAPI(
        title="kneecast",
        version=package_version(),
        summary="Real-time knee-angle forecasting: WebSocket streaming (/v1/stream), batch /predict, KServe v2.",
        description="The WebSocket protocol of `/v1/stream` is specified in docs/PROTOCOL.md.",
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    app.include_router(router)
    app.add_api_websocket_route("/v1/stream", stream_endpoint)
    app.add_middleware(HttpMiddleware, runtime=runtime, routes=[*router.routes, *app.routes])
    return app
