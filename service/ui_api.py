"""The live page: static files at `/ui/` (public, they hold no data) and the synthetic recording it plays.

The recording is generated on request by kneecast.gait.synth (numpy only, so the serving install has
it) rather than bundled: any length, no binary blob in the repository. It sits behind the bearer token
like every data route, because generating it costs CPU.
"""

from __future__ import annotations

import asyncio
import json
import struct
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import RedirectResponse, Response
from fastapi.staticfiles import StaticFiles

from kneecast.gait.synth import MODES, generate_trials

UI_DIR = Path(__file__).resolve().parent / "ui"
RECORDING_MEDIA_TYPE = "application/vnd.kneecast.recording"

router = APIRouter()


def mount(app) -> None:
    """`/ui/` serves index.html, app.js, sender.js, style.css; `/ui` redirects there so relative URLs resolve."""
    app.mount("/ui/", StaticFiles(directory=UI_DIR, html=True), name="ui")


@router.get("/ui", include_in_schema=False)
async def ui_root():
    return RedirectResponse("/ui/")


@lru_cache(maxsize=4)
def synthetic_recording(mode: str, seconds: float, seed: int) -> bytes:
    """uint32 header length, a JSON header (channels, rate, target) padded to 4 bytes, then float32 [frames, channels] frame-major."""
    # a synthetic trial lasts ~25-30 s and starts and ends standing: consecutive trials are joined
    trials = generate_trials(subjects=1, minutes=seconds / 60 + 0.5, seed=seed, modes=(mode,))
    trial = trials[0]
    data = np.concatenate([t.data for t in trials])[: int(seconds * trial.sample_rate_hz)].astype("<f4")
    header = json.dumps({
        "name": f"synthetic {mode} (seed {seed})", "channels": trial.schema.names, "sample_rate_hz": trial.sample_rate_hz,
        "frames": len(data), "target": trial.schema.target,
    }).encode()  # fmt: skip
    header += b" " * (-len(header) % 4)  # the values start 4-byte aligned, so the page reads them as a Float32Array in place
    return struct.pack("<I", len(header)) + header + data.tobytes()


SynthMode = Literal[MODES]  # an enum in the document; FastAPI refuses another value with its 422


@router.get(
    "/v1/recordings/synthetic", tags=["ui"], response_class=Response,
    responses={200: {"content": {RECORDING_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}}}},
)  # fmt: skip
async def synthetic(
    mode: SynthMode = Query("levelground"),
    seconds: float = Query(30.0, gt=0, le=120),
    seed: int = Query(0, ge=0),
):
    """A synthetic recording (kneecast.gait.synth) for the page to play: docs/ui.md "Recording format"."""
    body = await asyncio.to_thread(synthetic_recording, mode, seconds, seed)
    return Response(body, media_type=RECORDING_MEDIA_TYPE)
