"""`kneecast experiment --tiny` end to end, through the real command, and the real UCI recording."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from kneecast.training.zoo import ABLATIONS, ARCHITECTURES
from tests.common import REPO, UCI

PNG = b"\x89PNG\r\n\x1a\n"


def kneecast(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kneecast", *args], cwd=REPO, check=True, capture_output=True, text=True)


def test_tiny_experiment_writes_every_table_figure_and_number(tmp_path):
    out = tmp_path / "tiny"
    kneecast("experiment", "--tiny", "--out", str(out))
    results = json.loads((out / "results.json").read_text())
    assert list(results["models"]) == list(ARCHITECTURES)
    assert results["horizons_ms"] == [1, 20, 40, 60, 80, 100]
    for arch, model in results["models"].items():
        for convention in ("avg", "at"):
            for h in map(str, results["horizons_ms"]):
                assert set(model["metrics"][convention][h]) == {"mae", "rmse", "mape", "r2"}, (arch, h)
        assert model["inference"]["median_ms"] > 0
    # the floors are exact functions of the window, so the 1 ms persistence error is tiny next to 100 ms
    persistence = results["models"]["persistence"]["metrics"]["at"]
    assert persistence["1"]["mae"] < persistence["100"]["mae"]

    report = (out / "report.md").read_text()
    assert report.count("| Model | MAE (deg) | RMSE (deg) | MAPE | R² (%) |") == 2 * 6  # both conventions
    assert "## What was reduced against the paper" in report and "## Ablation" in report
    assert all(f"| {arch}" in report for arch in ARCHITECTURES) and "**" in report
    assert all(f"{v} MAE" in report for v in ABLATIONS)
    for figure in ("pred_vs_true.png", "mape.png", "inference_time.png"):
        assert (out / figure).read_bytes()[:8] == PNG

    # a re-run with the same arguments reuses every finished model instead of training again
    again = kneecast("experiment", "--tiny", "--out", str(out))
    assert "== " not in again.stdout
    assert json.loads((out / "results.json").read_text())["models"] == results["models"]


@pytest.mark.skipif(not UCI.exists(), reason="real UCI recording not present")
def test_real_uci_recording_trains_through_the_same_command(tmp_path):
    out = tmp_path / "uci"
    kneecast("experiment", "--tiny", "--data", str(UCI), "--format", "uci_lowerlimb", "--archs", "nlinear,persistence,constant-velocity",
             "--out", str(out))
    results = json.loads((out / "results.json").read_text())
    assert results["schema"] == "uci4emg" and results["data"]["windows"]["test"] > 0
    assert set(results["models"]) == {"nlinear", "persistence", "constant-velocity"}
