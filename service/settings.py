"""The service's one settings object: every knob, from `KNEECAST_*` environment variables or CLI flags.

Defaults are for the bundled model on a 2-core machine; the batching defaults come from the
measurement in README "Serving" (`kneecast loadtest --server-args ...`, 8 sessions, interleaved).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="KNEECAST_", protected_namespaces=())

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)

    # The model repository and what to serve from it.
    model_repository: Path = Path("models")
    model_name: str = "focalgatednet"
    model_version: int | None = Field(None, ge=1, description="None: the highest version")
    variant: Literal["fp32", "int8"] = "fp32"

    # onnxruntime: two cores shared with the event loop, so no spinning by default (a spinning
    # intra-op pool burns the core the event loop needs between batches). One thread per batch and
    # two workers (below) keep both cores busy with two batches at once, which one batch on two
    # threads does not (this model is too small to split well).
    intra_op_threads: int = Field(1, ge=1)
    inter_op_threads: int = Field(1, ge=1)
    spinning: bool = False
    # Default: "basic" for fp32 (the extended/all fusions made the bundled model ~9% slower per batch
    # on this CPU, README "Serving"), "all" for int8 (its QDQ -> int8-kernel fusion is an extended one).
    graph_optimization: Literal["disable", "basic", "extended", "all"] | None = Field(
        None, description="None: basic for fp32, all for int8"
    )
    warmup_runs: int = Field(20, ge=1)

    # Dynamic batcher (Triton-like): worker threads sharing one queue and the model's session.
    inference_workers: int = Field(2, ge=1)
    max_batch: int = Field(2, ge=1)
    max_queue_delay_ms: float = Field(0.0, ge=0)

    # Limits.
    max_sessions: int = Field(64, ge=1)
    max_message_bytes: int = Field(1 << 20, ge=64)
    max_frames_per_message: int = Field(1000, ge=1)
    max_gap_frames: int = Field(100, ge=0)
    idle_timeout_s: float = Field(30.0, gt=0)
    predict_max_batch: int = Field(256, ge=1)
    auth_token: str | None = Field(None, description="when set, `Authorization: Bearer <token>` on every route but health")

    # How long shutdown waits for in-flight predictions before closing sessions.
    shutdown_grace_s: float = Field(5.0, ge=0)
