"""What every tier of the tests shares: the checkout, the model repository under test, the real
recordings beside the checkout (tests that need them skip, saying so, when they are absent), and the
synthetic frames most service tests stream."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from kneecast.gait.synth import generate_trials

REPO = Path(__file__).resolve().parent.parent
# KNEECAST_TEST_MODELS points the tests at another repository (e.g. one exported on this machine).
MODELS = Path(os.environ.get("KNEECAST_TEST_MODELS", REPO / "models"))
REAL = REPO.parent / "shared" / "data" / "real"
BIOMECHZOO = REAL / "biomechzoo"
UCI = REAL / "uci_lowerlimb_1Nmar.txt"


def walking_frames(seed: int, frames: int | None = None) -> np.ndarray:
    """3 s of one synthetic subject walking on level ground (gait.synth, the bundled model's 40 channels),
    float32 and contiguous: the frames most service tests stream."""
    data = generate_trials(subjects=1, minutes=0.05, seed=seed, modes=("levelground",))[0].data
    return np.ascontiguousarray(data[:frames], dtype=np.float32)


def require_models() -> Path:
    """The model repository under test, or a skip that says where it was looked for."""
    if not (MODELS / "focalgatednet").is_dir():
        pytest.skip(f"no model repository at {MODELS} (set KNEECAST_TEST_MODELS)")
    return MODELS
