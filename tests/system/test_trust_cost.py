"""The cost of intervals and live scoring (loadtest/trust_cost.py), run small: two real servers side by
side, every window forecast in lock-step on both, and the server CPU per forecast of each in the JSON."""

from __future__ import annotations

import json

from kneecast.loadtest import trust_cost
from tests.common import require_models


def test_both_servers_forecast_every_window_and_the_json_says_what_each_cost(tmp_path):
    models = require_models()
    out = tmp_path / "trust-cost.json"
    assert trust_cost.main(["--out", str(out), "--seconds", "2", "--rounds", "1", "--models", str(models)]) == 0
    report = json.loads(out.read_text())
    assert report["provenance"]["command"].startswith("python -m kneecast.loadtest.trust_cost --out")
    (off,), (scoring,), (trust,) = (report["runs"][mode] for mode in ("off", "scoring", "trust"))
    assert off["forecasts"] == scoring["forecasts"] == trust["forecasts"] == (2000 - 128) // 10 + 1  # lock-step: none stale
    cost = {mode: run["server_cpu_ms_per_forecast"] for mode, run in (("off", off), ("scoring", scoring), ("trust", trust))}
    assert report["median_server_cpu_ms_per_forecast"] == cost and min(cost.values()) > 0
    assert report["extra_share"] == {mode: round(cost[mode] / cost["off"] - 1, 4) for mode in ("scoring", "trust")}
