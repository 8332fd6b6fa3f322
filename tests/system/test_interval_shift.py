"""The under-shift measurement (training/interval_shift.py) on the bundled synthetic model: a person of
another seed, scored the service's way; the session's online intervals come closer to their target
than the static ones on a wearer the calibration people do not stand for."""

from __future__ import annotations

import json

from kneecast.training import interval_shift
from tests.common import require_models


def test_online_intervals_track_a_new_person_closer_than_the_static_ones(tmp_path):
    models = require_models()
    out = tmp_path / "shift.json"
    assert interval_shift.main(["--out", str(out), "--models", str(models), "--synthetic-minutes", "0.2"]) == 0
    report = json.loads(out.read_text())
    (synthetic,) = report["scenarios"]
    assert synthetic["seconds"] > 40 and report["provenance"]["command"].startswith("python -m kneecast.training.interval_shift --out")
    rules = synthetic["rules"]
    assert rules["static"]["forecasts"] == rules["tracker"]["forecasts"] == rules["aci"]["forecasts"] > 3000
    for horizon in ("40", "100"):
        static, tracker = rules["static"]["coverage"][horizon], rules["tracker"]["coverage"][horizon]
        assert abs(tracker - 0.9) < abs(static - 0.9) and abs(tracker - 0.9) <= 0.02
    stretches = rules["tracker"]["stretches"]  # the stream is over 60 s: every 60 s stretch, sliding by 1 s
    checks = synthetic["running_error"]
    assert checks["degraded_notices"] == checks["flat_notices"] == 0 < checks["max_ratio"]  # a clean stream: no notice
    assert stretches["count"] >= 10 and all(abs(c - 0.9) <= 0.03 for c in stretches["worst"].values())
