"""The model manifest (`models/<name>/<version>/manifest.json`) as typed models, owned by neither side.

Export writes it, the service reads it; both import this module, which needs pydantic alone.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class ServingPolicy(BaseModel):
    """Per-model serving policy (Triton's config.pbtxt idea): every field optional, a flag overrides it.

    The names are those of the service's Settings fields, so a manifest value and a flag mean the same.
    """

    model_config = ConfigDict(extra="forbid")

    variant: Literal["fp32", "int8"] | None = None
    max_batch: int | None = Field(None, ge=1)
    max_queue_delay_ms: float | None = Field(None, ge=0)
    inference_workers: int | None = Field(None, ge=1)
    intra_op_threads: int | None = Field(None, ge=1)
    inter_op_threads: int | None = Field(None, ge=1)
    graph_optimization: Literal["disable", "basic", "extended", "all"] | None = None
