"""Fixtures the tiers share (tests/unit: in-process code, no server; tests/service: a real server on
127.0.0.1 and real clients; tests/system: the product as a user runs it, with fresh installs, HAProxy,
Chromium, load and chaos runs). Paths and helpers are in tests/common.py."""

from __future__ import annotations

import pytest

from kneecast.service.repository import LoadedModel, ModelRepository
from tests.common import require_models


@pytest.fixture(scope="session")
def reference() -> LoadedModel:
    """The bundled model opened with onnxruntime directly: the ground truth served forecasts are held to."""
    return ModelRepository(require_models()).load("focalgatednet")
