"""`kneecast closed-loop` (clients/closed_loop.py): the actuator model delays and smooths as stated,
and a joint fed the forecast tracks the knee better than one fed the last angle, offline and through
a real server whose measured latency lengthens the horizon."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kneecast.cli import main as kneecast
from kneecast.clients.closed_loop import Actuator, residual_lag_ms
from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from tests.common import MODELS, require_models


def test_the_actuator_is_its_transport_delay_after_a_second_order_loop():
    actuator = Actuator(lag_ms=40, bandwidth_hz=8, damping=0.7)
    assert actuator.group_delay_ms == pytest.approx(1e3 * 1.4 / (2 * math.pi * 8))
    step = actuator.track(np.r_[np.zeros(100), np.ones(1900)], 1000.0)
    assert np.all(step[:140] == 0) and step[141] > 0  # nothing moves before 100 frames + the 40 ms delay
    assert abs(step[-1] - 1.0) < 1e-3 and step.max() < 1.06  # settles; a 0.7-damped loop overshoots ~5 %
    t = np.arange(4000) / 1000.0
    wave = 30 * np.sin(2 * math.pi * 1.0 * t)  # a 1 Hz gait-like swing: the joint trails by delay + loop
    lag = residual_lag_ms(actuator.track(wave, 1000.0)[500:], wave[500:], 1000.0)
    assert abs(lag - (40 + actuator.group_delay_ms)) <= 3


def test_offline_the_forecast_cancels_most_of_the_lag_on_a_synthetic_walk(tmp_path, capsys):
    require_models()
    out = tmp_path / "closed-loop.json"
    assert kneecast(["closed-loop", "synthetic", "--seconds", "6", "--lag-ms", "40", "--models", str(MODELS), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    hold, cv, forecast = (report["commands"][c] for c in ("hold", "constant_velocity", "kneecast"))
    assert report["horizon_ms"] == round(40 + Actuator(40).group_delay_ms) and report["forecast_latency_ms"]["p50"] == 0
    assert forecast["rms_deg"] < cv["rms_deg"] < hold["rms_deg"] and report["rms_reduction_vs_hold"] >= 0.4
    assert hold["residual_lag_ms"] > 50 and abs(forecast["residual_lag_ms"]) < abs(hold["residual_lag_ms"])
    assert "kneecast lowers the RMS tracking error by" in capsys.readouterr().out


def test_through_a_real_server_the_measured_latency_lengthens_the_horizon(tmp_path):
    require_models()
    out = tmp_path / "closed-loop.json"
    with BackgroundServer(Settings(model_repository=MODELS, warmup_runs=1)) as server:
        assert kneecast(["closed-loop", "synthetic", "--seconds", "4", "--lag-ms", "40", "--url", server.ws_url, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    latency = report["forecast_latency_ms"]["p50"]
    assert 0 < latency < 50 and abs(report["horizon_ms"] - (40 + Actuator(40).group_delay_ms + latency)) <= 0.51  # p50 is rounded
    assert report["commands"]["kneecast"]["rms_deg"] < report["commands"]["hold"]["rms_deg"]


def test_a_recording_without_the_models_channels_is_refused_by_name(tmp_path):
    require_models()
    with pytest.raises(SystemExit, match="lacks the model's channels"):
        kneecast(["closed-loop", "synthetic", "--seconds", "3", "--model", "focalgatednet-biomechzoo", "--models", str(MODELS)])
