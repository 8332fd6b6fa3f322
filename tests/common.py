"""What every tier of the tests shares: the checkout, the model repository under test, the real
recordings beside the checkout (tests that need them skip, saying so, when they are absent), and the
synthetic frames most service tests stream."""

from __future__ import annotations

import os
import re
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


def readme_commands(sections=("## Serving", "## Monitoring")) -> list[str]:
    """The `curl` lines of the README's bash blocks in these sections, as written (the tests run them)."""
    text = (REPO / "README.md").read_text()
    commands = []
    for section in sections:
        body = text.split(section + "\n", 1)[1].split("\n## ", 1)[0]
        for block in re.findall(r"```(?:bash|sh)\n(.*?)```", body, re.S):
            commands += [line for line in block.splitlines() if line.startswith("curl ")]
    return commands
