"""The wire protocol v1 (and its v1.1 sub-streams, §7) of docs/PROTOCOL.md, shared by the service and the clients.

Every message as a pydantic model, the binary frame codec and the one table of error codes. Both
sides import this module, so a field renamed here is renamed for both; it needs pydantic and numpy
alone (no FastAPI, no onnxruntime), so a controller can install the client without the service.
Keep this file and docs/PROTOCOL.md in step: clients are built from the document.
"""

from __future__ import annotations

import json
import struct
from typing import Annotated, Literal, NamedTuple, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, model_serializer, field_validator

PROTOCOL_VERSION = 1
BINARY_HEADER = struct.Struct("<QI")  # uint64 first_seq, uint32 n_frames; float32 values follow
STREAM_BYTE = 11  # v1.1: the top byte of n_frames is the sub-stream id (0 in every v1 message), n_frames its low 24 bits
DEFAULT_HORIZONS_MS = (20.0, 60.0, 100.0)


class ErrorCode(NamedTuple):
    close_code: int | None  # WebSocket close code; None = recoverable (only the offending message is refused)
    http_status: int  # the status an HTTP route answers with (KServe v2 answers 400 unless this is 404)


# Every stable error code, for every transport.
ERROR_CODES: dict[str, ErrorCode] = {
    "invalid_json": ErrorCode(None, 422),
    "invalid_message": ErrorCode(None, 422),
    "unknown_message_type": ErrorCode(None, 422),
    "not_started": ErrorCode(None, 422),
    "already_started": ErrorCode(None, 422),
    "unknown_model": ErrorCode(None, 404),
    "unknown_channel": ErrorCode(None, 422),
    "missing_channel": ErrorCode(None, 422),
    "duplicate_channel": ErrorCode(None, 422),
    "unsupported_horizon": ErrorCode(None, 422),
    "wrong_encoding": ErrorCode(None, 422),
    "wrong_channel_count": ErrorCode(None, 422),
    "non_finite": ErrorCode(None, 422),
    "too_many_frames": ErrorCode(None, 422),
    "bad_binary_header": ErrorCode(None, 422),
    "unknown_stream": ErrorCode(None, 422),  # v1.1: frames naming a sub-stream the start did not declare
    "unsupported_interval": ErrorCode(None, 422),  # v1.2: a coverage the model's manifest did not calibrate
    "inference_failed": ErrorCode(None, 500),
    "message_too_large": ErrorCode(1009, 413),
    "unauthorized": ErrorCode(1008, 401),
    "too_many_sessions": ErrorCode(1013, 503),
    "idle_timeout": ErrorCode(1001, 408),
    "shutting_down": ErrorCode(1001, 503),
    "model_unloaded": ErrorCode(1001, 503),  # the session's model version was unloaded (POST /v2/repository/.../unload)
    "internal_error": ErrorCode(1011, 500),
    # observer sockets (/v1/sessions/{id}/observe)
    "unknown_session": ErrorCode(1008, 404),
    "too_many_observers": ErrorCode(1013, 503),
    # HTTP only (/predict, KServe v2)
    "wrong_window_count": ErrorCode(None, 422),
    "wrong_frame_count": ErrorCode(None, 422),
    "bad_shape": ErrorCode(None, 422),
    "batch_too_large": ErrorCode(None, 413),
    "unsupported_media_type": ErrorCode(None, 415),
    # the model repository routes (/v2/repository/...)
    "model_control_disabled": ErrorCode(None, 403),  # load/unload on a server started with --model-control none
    "model_load_failed": ErrorCode(None, 409),  # the version failed verification or would not open: the served ones stay
    "last_served_version": ErrorCode(None, 409),  # unloading it would leave the model's unpinned sessions with nothing
    "model_busy": ErrorCode(None, 409),  # that version is loading or unloading already
}


class ProtocolError(Exception):
    """A refused request with a stable code; every transport renders it through ERROR_CODES.

    `seq` is the offending frames message's first seq when known (streaming), `loc` the path of the
    offending value inside an HTTP body (e.g. ["windows", 2, 17]).
    """

    def __init__(self, code: str, message: str, seq: int | None = None, loc: list | None = None):
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(message)
        self.code, self.message, self.seq, self.loc = code, message, seq, loc

    @property
    def close_code(self) -> int | None:
        return ERROR_CODES[self.code].close_code

    @property
    def http_status(self) -> int:
        return ERROR_CODES[self.code].http_status


# --- the binary frame codec (PROTOCOL §1.3) -----------------------------------------------------


def encode_binary_frames(first_seq: int, frames: np.ndarray, stream: int = 0) -> bytes:
    """Frames [n, N] as one binary frames message; `stream` is the v1.1 sub-stream id (0 = v1)."""
    frames = np.ascontiguousarray(frames, dtype="<f4")
    return BINARY_HEADER.pack(first_seq, frames.shape[0] | stream << 24) + frames.tobytes()


def decode_binary_frames(payload: bytes, n_channels: int, max_frames: int) -> tuple[int, np.ndarray]:
    """A binary frames message -> (first_seq, float32 [n, n_channels]) without copying."""
    if len(payload) < BINARY_HEADER.size:
        raise ProtocolError("bad_binary_header", f"binary message of {len(payload)} bytes is shorter than the 12-byte header")
    seq, n = BINARY_HEADER.unpack_from(payload)
    if n == 0:
        raise ProtocolError("bad_binary_header", "n_frames is 0", seq)
    if n > max_frames:
        raise ProtocolError("too_many_frames", f"{n} frames in one message, the limit is {max_frames}", seq)
    expected = BINARY_HEADER.size + 4 * n * n_channels
    if len(payload) != expected:
        raise ProtocolError(
            "wrong_channel_count",
            f"binary message is {len(payload)} bytes; {n} frames x {n_channels} channels need {expected} (12 + 4*n*N)",
            seq,
        )
    return seq, np.frombuffer(payload, dtype="<f4", offset=BINARY_HEADER.size).reshape(n, n_channels)


def decode_substream_frames(payload: bytes, channels_per_stream: list[int], max_frames: int) -> tuple[int, int, np.ndarray]:
    """v1.1: a binary frames message of a session with sub-streams -> (stream id, first_seq, frames)."""
    if len(payload) < BINARY_HEADER.size:
        return (0, *decode_binary_frames(payload, channels_per_stream[0], max_frames))  # refused as bad_binary_header
    stream = payload[STREAM_BYTE]
    if stream >= len(channels_per_stream):
        raise ProtocolError("unknown_stream", f"binary header names sub-stream {stream}; the start declared "
                                              f"{len(channels_per_stream)} (ids 0..{len(channels_per_stream) - 1})",
                            BINARY_HEADER.unpack_from(payload)[0])  # fmt: skip
    v1_payload = payload[:STREAM_BYTE] + b"\x00" + payload[STREAM_BYTE + 1 :]
    return (stream, *decode_binary_frames(v1_payload, channels_per_stream[stream], max_frames))


def encode_json_frames(first_seq: int, frames: np.ndarray, stream: str | None = None) -> str:
    """Frames [n, N] as one JSON frames message; `stream` names the v1.1 sub-stream."""
    message = {"type": "frames", "seq": first_seq, "data": np.asarray(frames, dtype=np.float32).tolist()}
    return json.dumps(message if stream is None else {**message, "stream": stream})


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- client -> server --------------------------------------------------------------------------


class SubStream(Message):
    """v1.1: one sub-stream of a session; its sample seq is at time seq / rate_hz on the session's clock."""

    name: str = Field(min_length=1)
    rate_hz: float = Field(gt=0, le=100_000)
    channels: list[str] = Field(min_length=1)


class Start(Message):
    type: Literal["start"]
    channels: list[str] | None = None
    streams: list[SubStream] | None = Field(None, min_length=1, max_length=255)  # v1.1; with it, no `channels`
    max_wait_ms: float | None = Field(None, gt=0, le=1000)  # v1.1: the aligner's lookahead (default: slowest period)
    stride: int = Field(10, ge=1, le=10000)
    horizons_ms: list[float] | None = Field(None, min_length=1)
    trajectory: bool = False
    encoding: Literal["json", "binary"] = "json"
    model: str | None = None
    version: int | None = None
    # v1.2: forecast intervals at these coverages (each calibrated in the model's manifest, e.g. 0.9)
    intervals: list[float] | None = Field(None, min_length=1, max_length=3)
    notices: bool = False  # v1.2: send `notice` messages (a channel gone flat, and its recovery)

    @field_validator("intervals")
    @classmethod
    def coverages_between_0_and_1(cls, coverages: list[float] | None) -> list[float] | None:
        if coverages is not None and not all(0 < c < 1 for c in coverages):
            raise ValueError(f"each coverage must be between 0 and 1 (e.g. 0.9), got {coverages}")
        return coverages


class Frames(Message):
    """JSON frames; `data` is validated as an array by numpy (fast), not element by element here."""

    type: Literal["frames"]
    seq: int = Field(ge=0, lt=1 << 64)
    data: list
    stream: str | None = None  # v1.1: the sub-stream's name (default: the first declared)


# One parse for every client text message: pydantic's Rust JSON parser is ~5x faster than json.loads
# on frames of float32 values printed with 17 digits, and the `type` tag picks the model.
ClientMessage = TypeAdapter(Annotated[Union[Start, Frames], Field(discriminator="type")])


# --- server -> client --------------------------------------------------------------------------


def without_none(data: dict, field: str) -> dict:
    """A message's data without a later version's field while it is None: a client of the earlier
    version gets that version's message, byte for byte."""
    if data.get(field) is None:
        data.pop(field, None)
    return data


class Limits(BaseModel):
    max_message_bytes: int
    max_frames_per_message: int
    idle_timeout_s: float
    max_gap_frames: int
    max_sessions: int


class Ready(BaseModel):
    type: Literal["ready"] = "ready"
    session: str
    model: str
    version: int
    variant: str
    channels: list[str]
    sample_rate_hz: float
    seq_len: int
    pred_len: int
    stride: int
    horizons_ms: list[float]
    trajectory: bool
    encoding: Literal["json", "binary"]
    limits: Limits
    intervals: list[float] | None = None  # v1.2: the coverages the start asked for; absent without them

    @model_serializer(mode="wrap")
    def _v1_without_intervals(self, handler):
        return without_none(handler(self), "intervals")


class Warming(BaseModel):
    type: Literal["warming"] = "warming"
    seq: int
    frames_needed: int


class Gap(BaseModel):
    type: Literal["gap"] = "gap"
    seq: int
    expected_seq: int
    frames: int
    action: Literal["held", "reset", "dropped"]
    stream: str | None = None  # v1.1: the sub-stream the event is about; absent from v1 gap messages

    @model_serializer(mode="wrap")
    def _v1_without_stream(self, handler):
        return without_none(handler(self), "stream")


class ChannelNotice(BaseModel):
    """v1.2, to sessions started with `notices: true`: the forecast is no longer what the model's card
    promises (service.degradation), and later that it is again. `reason` "flat": `channel` read one
    value for FLAT_S (a loose electrode, a stalled sensor); "error": the session's scored forecasts of
    the last second were over twice the validation people's 90 % error (`channel` is the forecast
    target). Forecasts go on either way."""

    type: Literal["notice"] = "notice"
    code: Literal["forecast_degraded", "forecast_recovered"]
    seq: int  # the last frame of the message that showed it
    channel: str
    reason: Literal["flat", "error"]


class Latency(BaseModel):
    queue: float
    inference: float
    total: float


class Interval(BaseModel):
    """v1.2: the forecast interval at one coverage, per horizon (the order of `horizons_ms`)."""

    coverage: float
    lower_deg: list[float]
    upper_deg: list[float]


class Prediction(BaseModel):
    type: Literal["prediction"] = "prediction"
    seq: int
    horizons_ms: list[float]
    knee_angle_deg: list[float]
    trajectory: list[float] | None = None
    intervals: list[Interval] | None = None  # v1.2: one per coverage the start asked for
    latency_ms: Latency
    batch_size: int
    stale_replaced: int


class Error(BaseModel):
    type: Literal["error"] = "error"
    code: str
    message: str
    seq: int | None = None


# One parse for every server message: a missing or renamed field fails here, on the client, loudly.
ServerMessage = TypeAdapter(Annotated[Union[Ready, Warming, Gap, ChannelNotice, Prediction, Error], Field(discriminator="type")])


# --- observing a session (/v1/sessions, /v1/sessions/{id}/observe) ------------------------------


class IntervalAccuracy(BaseModel):
    """v1.2: one coverage's live record in a session: the share of scored forecasts whose truth fell
    inside the interval they were sent with, and the half width the next forecast gets, per horizon."""

    coverage: float
    observed_coverage: list[float | None]
    half_width_deg: list[float]


class SessionAccuracy(BaseModel):
    """v1.2: a session's running accuracy, from its forecasts scored when their truth arrived."""

    horizons_ms: list[float]
    forecasts_scored: int
    mae_deg: list[float | None] = Field(description="mean absolute error since the start, per horizon; null before any is scored")
    intervals: list[IntervalAccuracy] | None = None  # the coverages the session asked for


class SessionInfo(BaseModel):
    id: str
    model: str
    version: int
    age_s: float = Field(description="seconds since the session's start")
    frames_per_s: float = Field(description="frames received per second since the start (filled gap frames not counted)")
    observers: int
    accuracy: SessionAccuracy | None = None  # v1.2: with live scoring on (the default)


class SessionList(BaseModel):
    sessions: list[SessionInfo]


class Observing(BaseModel):
    """An observer's first message: the observed session's `ready` and the channel that is forecast."""

    type: Literal["observing"] = "observing"
    session: str
    target: str
    ready: Ready


# --- POST /predict -----------------------------------------------------------------------------


class PredictRequest(Message):
    # minItems documents what service.tensors.check_batch refuses (as wrong_window_count, the code
    # clients test for); seq_len and channels depend on the model a request picks, so they are prose.
    windows: list[list[list[float]]] = Field(
        description="[B, seq_len, channels] raw sensor values in model channel order; B >= 1, seq_len and channels "
        "those of the chosen model (GET /v1/models), else 422 wrong_frame_count / wrong_channel_count",
        json_schema_extra={"minItems": 1},
    )
    horizons_ms: list[float] | None = Field(None, min_length=1)
    trajectory: bool = False
    intervals: list[float] | None = Field(
        None, min_length=1, max_length=3, description="v1.2: coverages calibrated in the model's manifest (e.g. 0.9), else 422 unsupported_interval"
    )


class BatchInterval(BaseModel):
    """v1.2: the calibrated interval at one coverage for each window [B] and horizon (static: a batch
    brings no truth to adapt it with)."""

    coverage: float
    lower_deg: list[list[float]]
    upper_deg: list[list[float]]


class PredictResponse(BaseModel):
    model: str
    version: int
    variant: str
    horizons_ms: list[float]
    predictions: list[list[float]]
    trajectory: list[list[float]] | None = None
    intervals: list[BatchInterval] | None = None
    latency_ms: Latency


class ErrorItem(BaseModel):
    loc: list[str | int] = Field(description='where the refused value is, e.g. ["body", "windows", 2, 17]')
    msg: str
    type: str = Field(description="the error code (ERROR_CODES), or pydantic's for a malformed body")


class ErrorDetails(BaseModel):
    """How /predict refuses a request: FastAPI's validation-error shape, for every status."""

    detail: list[ErrorItem]


class DetailMessage(BaseModel):
    """A refusal outside a route's own rules (bearer token, a plain GET on the WebSocket route)."""

    detail: str


class RuntimeCandidate(BaseModel):
    """One runtime and precision `--runtime auto` considered: refused (why), or timed at start."""

    runtime: str
    variant: str
    refused: str | None = None
    loaded_ms_per_window: float | None = Field(None, description="one engine worker's time per window while every worker runs at once")
    p50_ms: float | None = Field(None, description="batch-1 median with nothing else running")


class ServedRuntime(BaseModel):
    """What computes a model's forecasts and why: `by` "auto" (timed at start) or "pinned" (a flag or the manifest)."""

    chosen: str  # e.g. "openvino bf16"
    by: Literal["auto", "pinned"]
    candidates: list[RuntimeCandidate]


class ServedModel(BaseModel):
    name: str
    version: int
    variant: str
    ready: bool
    runtime: ServedRuntime | None = None
    manifest: dict


class ModelList(BaseModel):
    models: list[ServedModel]


# --- Open Inference Protocol (KServe v2) -------------------------------------------------------


class V2Tensor(BaseModel):
    name: str
    shape: list[int]
    datatype: Literal["FP32"]
    data: list = Field(description="row-major values, flat or nested")


class V2InferRequest(BaseModel):
    id: str | None = None
    inputs: list[V2Tensor] = Field(min_length=1, max_length=1)
    outputs: list[dict] | None = None
    parameters: dict | None = None


class V2InferResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[V2Tensor]


class V2TensorMeta(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class V2Error(BaseModel):
    """How every KServe v2 route refuses a request (400, 404)."""

    error: str


class RepositoryIndexRequest(BaseModel):
    """`POST /v2/repository/index`: `ready: true` lists only the versions being served."""

    model_config = ConfigDict(extra="forbid", strict=True)
    ready: bool = False


class RepositoryModel(BaseModel):
    """One model version of the repository and what the server does with it."""

    name: str
    version: str
    state: Literal["READY", "UNAVAILABLE", "LOADING", "UNLOADING"]
    reason: str = Field("", description="why it is UNAVAILABLE: not loaded, unloaded, or the load's error")


class RepositoryParameters(BaseModel):
    model_config = ConfigDict(extra="forbid")
    version: int | None = Field(None, ge=1, description="load: the version (default: the highest in the repository); unload: the version (default: every served one)")

    @field_validator("version", mode="before")
    @classmethod
    def _json_integer(cls, value):
        """A JSON integer (2 or 2.0, as JSON Schema has it), never a string or a boolean."""
        if isinstance(value, (str, bool)):
            raise ValueError("must be a JSON integer")
        return value


class RepositoryRequest(BaseModel):
    """The body of `load` and `unload` (optional)."""

    model_config = ConfigDict(extra="forbid", strict=True)
    parameters: RepositoryParameters = RepositoryParameters()


class V2ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class V2Live(BaseModel):
    live: bool


class V2Ready(BaseModel):
    ready: bool


class V2ModelReady(BaseModel):
    name: str
    ready: bool


class V2ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[V2TensorMeta]
    outputs: list[V2TensorMeta]
