"""The Open Source Leg example (clients/examples/osl_feedforward.py) without a leg: the opensourceleg
SDK's soft-real-time loop and its offline DephyActuator, a recording as the sensors, a real server.

The example runs from .venv-osl (`make test` builds it: opensourceleg pins numpy < 2, which the
training tools here cannot share), against a server from this environment."""

from __future__ import annotations

import json
import subprocess

import pytest

from kneecast.loadtest.server_process import ServerProcess
from tests.common import REPO

OSL_PYTHON = REPO / ".venv-osl" / "bin" / "python"


def test_the_open_source_leg_controller_runs_offline_and_feeds_the_forecast_forward(tmp_path):
    if not OSL_PYTHON.exists():
        pytest.skip("no .venv-osl: `make .venv-osl/.installed` (make test builds it) installs opensourceleg beside kneecast")
    out = tmp_path / "osl.json"
    with ServerProcess(["--model-repository", str(REPO / "models")]) as server:
        run = subprocess.run([str(OSL_PYTHON), "-m", "kneecast.clients.examples.osl_feedforward", "synthetic", "--url", server.ws_url,
                              "--offline", "--seconds", "8", "--lag-ms", "40", "--json", str(out)],
                             cwd=tmp_path, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert "Offline mode enabled" in run.stderr  # the SDK's own OfflineMixin patched the actuator
    figures = json.loads(out.read_text())
    assert figures["offline"] and figures["actuator"] == "DephyActuator" and figures["control_mode"] == "POSITION"
    assert figures["iterations"] == figures["frames"] > 7900 and figures["errors"] == {}  # one iteration per frame
    assert figures["forecasts_received"] >= 0.8 * 8000 / 10  # about one per stride, through the link thread
    assert figures["commands_from_forecast"] > 0.95  # after the first forecast, the feedforward is nearly always fresh
    assert figures["loop_period_ms"]["p50"] == pytest.approx(1.0, abs=0.1)  # the SDK's loop keeps the recording's rate
    assert figures["tracking_rms_deg"]["kneecast"] < 0.5 * figures["tracking_rms_deg"]["hold"]
