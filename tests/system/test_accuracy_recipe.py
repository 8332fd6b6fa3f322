"""docs/report/accuracy/run_all.sh, the reproduction command of every accuracy table: each target runs at a
scale of seconds (TINY=1), so a changed signature or flag breaks this test, not a reader; the tables it
writes carry their provenance; a stored run is not reused once the code or the arguments change."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from kneecast.training.zoo import ARCHITECTURES
from tests.common import REAL, REPO

RUN_ALL = REPO / "docs" / "report" / "accuracy" / "run_all.sh"
TARGETS = re.findall(r"^([a-z-]+)\) set --", RUN_ALL.read_text(), re.MULTILINE)


def run(target: str, out: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "TINY": "1", "OUT": str(out), "PY": sys.executable, "DATA": str(REAL)}
    return subprocess.run(["sh", str(RUN_ALL), target], cwd=REPO, env=env, capture_output=True, text=True, timeout=900)


def test_every_target_names_zoo_models_only_and_the_usage_lists_them_all():
    assert len(TARGETS) == 8
    for variable in ("CANDIDATES", "FINAL"):
        line = re.search(rf"^{variable}=(\S+)$", RUN_ALL.read_text(), re.MULTILINE).group(1)
        served = re.search(r"^SERVED=(\S+)$", RUN_ALL.read_text(), re.MULTILINE).group(1)
        assert set(line.replace("$SERVED", served).split(",")) <= set(ARCHITECTURES)
    usage = re.search(r"usage: \$0 ([a-z|-]+)", RUN_ALL.read_text()).group(1).split("|")
    assert usage == TARGETS


@pytest.mark.parametrize("target", TARGETS)
def test_each_target_runs_at_tiny_scale_and_writes_its_table(target, tmp_path):
    if not target.startswith("synthetic") and not REAL.is_dir():
        pytest.skip(f"{REAL} is absent (the real recordings live in ../shared/data/real/)")
    result = run(target, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((tmp_path / target / "summary.json").read_text())
    assert {"cpu", "date", "commit", "command"} <= set(summary["provenance"])
    assert summary["args"]["score"] == ("val" if target.endswith("-design") else "test")
    for arch, horizons in summary["summary"].items():
        assert set(horizons) == {"1", "10", "20", "40", "60", "80", "100"}, arch
    assert "| persistence (floor) |" in (tmp_path / target / "report.md").read_text()


def test_a_stored_run_is_keyed_by_the_arguments(tmp_path):
    if not REAL.is_dir():
        pytest.skip(f"{REAL} is absent")
    base = [sys.executable, str(RUN_ALL.parent / "compare.py"), "--data", str(REAL / "uci_lowerlimb_1Nmar.txt"),
            "--format", "uci_lowerlimb", "--archs", "nlinear", "--seeds", "0", "--epochs", "1",
            "--max-train-windows", "32", "--test-windows", "32", "--out", str(tmp_path)]
    for extra in ([], [], ["--lr", "0.01"]):
        assert subprocess.run(base + extra, cwd=REPO, capture_output=True, text=True, timeout=300).returncode == 0
    stored = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(stored) == 2 and all(name.startswith("paper-nlinear-0-") for name in stored)  # the repeat resumed


def test_the_bundled_real_data_model_s_recipe_runs_at_tiny_scale_and_writes_its_card(tmp_path):
    if not (REAL / "biomechzoo").is_dir():
        pytest.skip(f"{REAL} is absent")
    out, card = tmp_path / "focalgatednet-biomechzoo" / "2", tmp_path / "card.json"
    result = subprocess.run([sys.executable, str(RUN_ALL.parent / "bundle_biomechzoo.py"), "--data", str(REAL / "biomechzoo"),
                             "--epochs", "1", "--max-train-windows", "32", "--out", str(out), "--card", str(card)],
                            cwd=REPO, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    written = json.loads(card.read_text())
    assert written["people"]["test"] == written["never_seen"] == ["HC003", "HC034", "HC042"]
    assert not set(written["people"]["test"]) & set(written["people"]["train"] + written["people"]["validation"])
    assert {"cpu", "date", "commit", "command"} <= set(written["provenance"])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["training_data"]["held_out"] == ["HC003", "HC034", "HC042"]
    assert manifest["training_data"]["validation_people"] == ["HC030", "HC038", "HC044"]
