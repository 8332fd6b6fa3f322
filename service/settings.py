"""The service's one settings object: every knob, from `KNEECAST_*` environment variables or CLI flags.

Defaults are for the bundled model on a 2-core machine; the batching defaults come from the
measurements in docs/serving.md, "Inference workers" (`kneecast loadtest --server-args ...`, 8
sessions, interleaved).

The per-model serving fields (SERVING_FIELDS) can also come from a manifest's `serving` block:
a flag or environment variable given explicitly wins, then the manifest, then the default here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from kneecast.manifest import ServingPolicy


# The bundled demonstration model: the default for requests that name no model when several are served.
BUNDLED_DEFAULT_MODEL = "focalgatednet"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="KNEECAST_", protected_namespaces=())

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)

    # The model repository and what to serve from it.
    model_repository: Path = Path("models")
    model: Annotated[list[str], NoDecode] = Field(
        [], description="NAME[:VERSION] to serve (repeatable; env: comma-separated); none: every model, each at its highest version"
    )
    default_model: str | None = Field(
        None, description=f"NAME[:VERSION] for requests that name none; default: the only model, else {BUNDLED_DEFAULT_MODEL} when served"
    )
    variant: Literal["auto", "fp32", "int8", "bf16"] = Field(
        "fp32", description="auto: chosen by timing at start among those the export admits (service.runtime_choice); bf16: the fp32 file computed in bfloat16 (--runtime openvino)"
    )
    runtime: Literal["auto", "onnxruntime", "openvino"] = Field(
        "onnxruntime", description="what runs the graph (service.backends); auto: chosen by timing at start, with --variant auto the precision too; openvino needs pip install 'kneecast[openvino]'"
    )

    # onnxruntime: two cores shared with the event loop, so no spinning by default (a spinning
    # intra-op pool burns the core the event loop needs between batches). One thread per batch and
    # two workers (below) keep both cores busy with two batches at once, which one batch on two
    # threads does not (this model is too small to split well).
    intra_op_threads: int = Field(1, ge=1)
    inter_op_threads: int = Field(1, ge=1)
    spinning: bool = False
    # Default: "basic" for fp32 (the extended/all fusions made the bundled model ~9% slower per batch
    # on this CPU, docs/serving.md), "all" for int8 (its QDQ -> int8-kernel fusion is an extended one).
    graph_optimization: Literal["disable", "basic", "extended", "all"] | None = Field(
        None, description="None: basic for fp32, all for int8"
    )
    warmup_runs: int = Field(20, ge=1)

    # Dynamic batcher (Triton-like): worker threads sharing one queue and the model's session.
    inference_workers: int = Field(2, ge=1)
    max_batch: int = Field(1, ge=1)  # a batch of 2 costs this model 1.8-2x one window: batching only makes the first wait
    max_queue_delay_ms: float = Field(0.0, ge=0)
    probation_s: float = Field(
        5.0, ge=0, description="a streaming session's windows yield to those of older sessions for this long after its start, so connection churn never delays a running controller"
    )

    live_scoring: bool = Field(
        True, description="score each streamed forecast when its truth arrives (kneecast_forecast_abs_error_deg) and adapt the intervals a session asked for to its wearer"
    )

    # The model repository while the server runs (KServe v2 / Triton repository extension, docs/serving.md).
    model_control: Literal["none", "explicit", "poll"] = Field(
        "none", description="none: the models served at start stay (POST /v2/repository/index still lists the repository); explicit: POST /v2/repository/models/NAME/load and /unload change them; poll: also load each model's new highest version as it appears"
    )
    repository_poll_s: float = Field(5.0, gt=0, description="with --model-control poll: how often the repository is scanned for new versions")

    # Limits.
    max_sessions: int = Field(64, ge=1)
    max_message_bytes: int = Field(1 << 20, ge=64)
    max_frames_per_message: int = Field(1000, ge=1)
    max_gap_frames: int = Field(100, ge=0)
    idle_timeout_s: float = Field(30.0, gt=0)
    predict_max_batch: int = Field(256, ge=1)
    max_observers: int = Field(4, ge=0, description="read-only observer sockets per streaming session")
    auth_token: str | None = Field(None, description="when set, `Authorization: Bearer <token>` on every route but health")

    # Transport limits, applied by uvicorn (service.uvicorn_server; docs/serving.md "Transport limits").
    ws_ping_interval_s: float = Field(1.0, gt=0, description="the server pings every WebSocket this often (a ping also measures how far behind the client reads)")
    ws_ping_timeout_s: float = Field(10.0, gt=0, description="a WebSocket peer that leaves a ping unanswered this long is dropped")
    max_client_lag_s: float = Field(
        0.25, gt=0, description="a WebSocket client reading further behind than this (a ping unanswered this long) gets no new forecasts computed until it catches up; its windows count as stale (0.25: a forecast read that late is past the longest horizon)"
    )
    keep_alive_timeout_s: float = Field(5.0, gt=0, description="an idle kept-alive HTTP connection is closed after this")
    header_timeout_s: float = Field(10.0, gt=0, description="a request line and headers not complete this long after they began are dropped (slow loris)")
    max_header_bytes: int = Field(16384, ge=1024, description="a request line and headers larger than this get 431")
    max_connections: int = Field(512, ge=1, description="open connections (HTTP and WebSocket) beyond which a new request gets 503")
    max_connection_rate: float = Field(
        10.0, ge=0, description="new connections per second from one client address beyond which it gets 429 (0: no limit; behind a load balancer, limit there)"
    )
    connection_burst: int = Field(64, ge=1, description="new connections one client address may open at once before max_connection_rate applies (64: as many as the default max_sessions, a whole lab's clients starting together)")
    ws_send_buffer_bytes: int = Field(
        65536, ge=0, description="kernel send buffer of a WebSocket (0: the kernel's autotuned one); a client that stops reading fills it in seconds, and its windows are then dropped before inference"
    )

    # How long shutdown waits for in-flight predictions before closing sessions.
    shutdown_grace_s: float = Field(5.0, ge=0)

    @field_validator("model", mode="before")
    @classmethod
    def split_model_list(cls, value):
        """KNEECAST_MODEL=a,b:2 as well as repeated --model flags."""
        if isinstance(value, str):
            return [part.strip() for part in value.split(",") if part.strip()]
        return value


SERVING_FIELDS = tuple(ServingPolicy.model_fields)  # variant, max_batch, ..., graph_optimization


@dataclass(frozen=True)
class ModelServing:
    """One model's resolved serving config: every value decided (flag > manifest > default)."""

    variant: str
    runtime: str
    max_batch: int
    max_queue_delay_ms: float
    inference_workers: int
    intra_op_threads: int
    inter_op_threads: int
    graph_optimization: str | None  # None while the variant is "auto"
    spinning: bool


def resolve_serving(settings: Settings, policy: ServingPolicy | None = None) -> ModelServing:
    """The precedence rule in one place: a setting given explicitly > the manifest's policy > the default."""

    def value(name: str):
        from_manifest = None if policy is None else getattr(policy, name)
        return getattr(settings, name) if name in settings.model_fields_set or from_manifest is None else from_manifest

    values = {name: value(name) for name in SERVING_FIELDS}
    if values["graph_optimization"] is None and values["variant"] != "auto":  # auto: per candidate (engine.open_candidate)
        values["graph_optimization"] = "all" if values["variant"] == "int8" else "basic"
    return ModelServing(**values, spinning=settings.spinning)


def parse_model_ref(ref: str) -> tuple[str, int | None]:
    """"NAME[:VERSION]" -> (name, version or None); ValueError names the bad reference."""
    name, _, version = ref.partition(":")
    if not name or (version and not (version.isascii() and version.isdigit())) or version == "0":
        raise ValueError(f"model reference {ref!r} is not NAME or NAME:VERSION (VERSION a positive integer)")
    return name, int(version) if version else None
