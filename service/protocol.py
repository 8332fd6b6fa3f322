"""Every message of docs/PROTOCOL.md as a pydantic model, the stable error codes and the binary layout.

Keep this file and docs/PROTOCOL.md in step: clients are built from the document.
"""

from __future__ import annotations

import struct
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

PROTOCOL_VERSION = 1
BINARY_HEADER = struct.Struct("<QI")  # uint64 first_seq, uint32 n_frames; float32 values follow
DEFAULT_HORIZONS_MS = (20.0, 60.0, 100.0)

# code -> WebSocket close code; None = recoverable (only the offending message is refused).
ERROR_CODES: dict[str, int | None] = {
    "invalid_json": None,
    "invalid_message": None,
    "unknown_message_type": None,
    "not_started": None,
    "already_started": None,
    "unknown_model": None,
    "unknown_channel": None,
    "missing_channel": None,
    "duplicate_channel": None,
    "unsupported_horizon": None,
    "wrong_encoding": None,
    "wrong_channel_count": None,
    "non_finite": None,
    "too_many_frames": None,
    "bad_binary_header": None,
    "inference_failed": None,
    "message_too_large": 1009,
    "unauthorized": 1008,
    "too_many_sessions": 1013,
    "idle_timeout": 1001,
    "shutting_down": 1001,
    "internal_error": 1011,
}


class ProtocolError(Exception):
    """A client mistake with a stable code; `seq` is the offending message's first seq when known."""

    def __init__(self, code: str, message: str, seq: int | None = None):
        assert code in ERROR_CODES or code in PREDICT_ERROR_CODES, code
        super().__init__(message)
        self.code, self.message, self.seq = code, message, seq

    @property
    def close_code(self) -> int | None:
        return ERROR_CODES.get(self.code)


# /predict-only codes (422 `type`), beside the shared ones above.
PREDICT_ERROR_CODES = ("wrong_window_count", "wrong_frame_count", "bad_shape", "batch_too_large", "unsupported_media_type")


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- client -> server --------------------------------------------------------------------------


class Start(Message):
    type: Literal["start"]
    channels: list[str] | None = None
    stride: int = Field(10, ge=1, le=10000)
    horizons_ms: list[float] | None = Field(None, min_length=1)
    trajectory: bool = False
    encoding: Literal["json", "binary"] = "json"
    model: str | None = None
    version: int | None = None


class Frames(Message):
    """JSON frames; `data` is validated as an array by numpy (fast), not element by element here."""

    type: Literal["frames"]
    seq: int = Field(ge=0, lt=1 << 64)
    data: list


# One parse for every client text message: pydantic's Rust JSON parser is ~5x faster than json.loads
# on frames of float32 values printed with 17 digits, and the `type` tag picks the model.
ClientMessage = TypeAdapter(Annotated[Union[Start, Frames], Field(discriminator="type")])


# --- server -> client --------------------------------------------------------------------------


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


class Latency(BaseModel):
    queue: float
    inference: float
    total: float


class Prediction(BaseModel):
    type: Literal["prediction"] = "prediction"
    seq: int
    horizons_ms: list[float]
    knee_angle_deg: list[float]
    trajectory: list[float] | None = None
    latency_ms: Latency
    batch_size: int
    stale_replaced: int


class Error(BaseModel):
    type: Literal["error"] = "error"
    code: str
    message: str
    seq: int | None = None


# --- POST /predict -----------------------------------------------------------------------------


class PredictRequest(Message):
    windows: list[list[list[float]]] = Field(description="[B, seq_len, channels] raw sensor values in model channel order")
    horizons_ms: list[float] | None = Field(None, min_length=1)
    trajectory: bool = False


class PredictResponse(BaseModel):
    model: str
    version: int
    variant: str
    horizons_ms: list[float]
    predictions: list[list[float]]
    trajectory: list[list[float]] | None = None
    latency_ms: Latency


class ServedModel(BaseModel):
    name: str
    version: int
    variant: str
    ready: bool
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


class V2ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[V2TensorMeta]
    outputs: list[V2TensorMeta]
