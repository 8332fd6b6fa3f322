"""`kneecast adapt` as a user runs it: a base version (exported with its checkpoint), a new wearer's
recording on disk, an adapted version published to a running server, and the refusals.

The base is a tiny model trained on synthetic person AB06; the wearer is AB07 of the same generator,
whom the base never saw, written as a Camargo-layout tree by `kneecast synth`.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import httpx
import numpy as np
import pytest
from kneecast.clients.http import predict
from kneecast.export.artifact import export_checkpoint, windows_from_dataset
from kneecast.gait.synth import generate_trials
from kneecast.gait.windows import Segment, WindowSpec
from kneecast.loadtest.server_process import ServerProcess
from kneecast.training.adapt import adapt, cut_timeline, publish
from kneecast.training.config import AdaptConfig
from kneecast.training.checkpoint import Checkpoint
from kneecast.training.data import DataConfig, build_dataset
from kneecast.training.train import TrainConfig, train_model

from kneecast.manifest import load_manifest

SPEC = WindowSpec(seq_len=32, label_len=16, pred_len=20)
DATA = DataConfig(subjects=2, minutes=0.25, train_stride=5, eval_stride=2)  # paper protocol: AB06 only
TINY = dict(d_model=16, n_heads=2, e_layers=1, d_layers=1, d_ff=32)
QUICK = ["--seconds", "20", "--epochs", "2", "--max-train-windows", "256", "--budget-s", "20"]


def kneecast(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "kneecast", *args], capture_output=True, text=True, timeout=600)
    if check:
        assert result.returncode == 0, result.stderr
    return result


@pytest.fixture(scope="module")
def trials():
    return generate_trials(subjects=2, minutes=0.25, seed=0)


@pytest.fixture(scope="module")
def repo(tmp_path_factory, trials):
    """models/tiny/1: the base, trained on AB06, with its checkpoint beside the graphs."""
    root = tmp_path_factory.mktemp("models")
    config = TrainConfig(epochs=1, lr=1e-3, max_train_windows=512, max_val_windows=128, progress=False, overrides=TINY)
    checkpoint = train_model("focalgatednet-anchored-slope", trials, SPEC, "compact", config, DATA, eval_limit=256)
    dataset = build_dataset(trials, SPEC, DATA, source="synthetic")
    export_checkpoint(checkpoint, root / "tiny" / "1", windows_from_dataset(dataset, max_eval=512, max_calibration=64), name="tiny")
    return root


@pytest.fixture(scope="module")
def wearer_tree(tmp_path_factory):
    out = tmp_path_factory.mktemp("wearer")
    kneecast("synth", str(out), "--subjects", "2", "--minutes", "0.25")
    return out


def test_the_timeline_is_cut_across_trials_in_order():
    parts = cut_timeline([100, 50, 80], [30, 120, 200])
    assert parts == [[Segment(0, 0, 30)], [Segment(0, 30, 100), Segment(1, 0, 20)],
                     [Segment(1, 20, 50), Segment(2, 0, 50)], [Segment(2, 50, 80)]]


def test_adapt_publishes_to_a_running_server_a_version_with_its_base_its_recording_and_both_mae_rows(repo, wearer_tree):
    out = repo / "tiny-ab07" / "1"
    with ServerProcess(["--model-repository", str(repo), "--model-control", "explicit", "--warmup-runs", "1"]) as server:
        result = kneecast("adapt", str(repo / "tiny" / "1"), "--data", str(wearer_tree), "--subject", "AB07", "--out", str(out),
                          "--publish", server.http_url, *QUICK)
        index = httpx.post(f"{server.http_url}/v2/repository/index", json={}, timeout=10).json()
        window = np.zeros((1, SPEC.seq_len, 40), np.float32)
        answer = predict(server.http_url, window, model="tiny-ab07")
    assert {"name": "tiny-ab07", "version": "1", "state": "READY", "reason": ""} in index
    assert answer.model == "tiny-ab07" and answer.version == 1
    summary = json.loads(result.stdout)
    assert "held-out MAE (deg) of wearer AB07" in result.stderr and f"{server.http_url}: serving tiny-ab07 v1" in result.stderr
    assert summary["subject"] == "AB07"

    base = load_manifest(repo / "tiny" / "1" / "manifest.json")
    manifest = load_manifest(out / "manifest.json")
    adaptation = manifest.adaptation
    assert adaptation.base == {"name": "tiny", "version": 1, "fp32_sha256": base.files["fp32"].sha256}
    assert adaptation.recording["subject"] == "AB07" and adaptation.recording["adapt_s"] == 20.0
    files = adaptation.recording["files"]
    assert files and all(len(f["sha256"]) == 64 for f in files) and all(f["path"].startswith(wearer_tree.name + "/AB") for f in files)
    assert set(adaptation.adapted_mae) == set(adaptation.base_mae) == set(summary["mae_deg"]["base"])
    assert all(adaptation.adapted_mae[h] <= adaptation.base_mae[h] + 1e-4 for h in adaptation.base_mae)  # else it is not written
    assert not adaptation.forced and set(adaptation.floors_mae) == {"persistence", "constant-velocity"}
    assert manifest.intervals.calibrated_on.split == "wearer" and manifest.intervals.calibrated_on.people == ["AB07"]
    assert manifest.checkpoint is not None and Checkpoint.load(out / manifest.checkpoint.path).data_summary["subjects"] == ["AB07"]


def test_an_adapted_model_worse_than_the_base_is_refused_unless_forced(repo, trials, tmp_path):
    base = Checkpoint.load(repo / "tiny" / "1" / "checkpoint.pt")
    adaptation = adapt(base, trials, AdaptConfig(seconds=20.0, epochs=1, max_train_windows=256), subject="AB07")
    worst = next(iter(adaptation.mae["base"]))
    adaptation.mae["adapted"][worst] = adaptation.mae["base"][worst] + 1.0
    manifest = load_manifest(repo / "tiny" / "1" / "manifest.json")
    with pytest.raises(ValueError, match=f"worse than the base at {worst} ms"):
        publish(adaptation, tmp_path / "refused" / "1", base_manifest=manifest, recording=[])
    assert not (tmp_path / "refused").exists()
    written = publish(adaptation, tmp_path / "forced" / "1", base_manifest=manifest, recording=[], force=True)
    assert written["adaptation"]["forced"] is True


def test_bad_input_gets_a_clear_error_and_writes_nothing(repo, wearer_tree, tmp_path):
    out = tmp_path / "never" / "1"
    cases = {
        "not a model version folder": [str(tmp_path), "--data", str(wearer_tree), "--subject", "AB07"],
        "holds 2 people (AB06, AB07): choose one with --subject": [str(repo / "tiny" / "1"), "--data", str(wearer_tree)],
        "subject 'AB99' is not in the recording": [str(repo / "tiny" / "1"), "--data", str(wearer_tree), "--subject", "AB99"],
        "lower --seconds or record longer": [str(repo / "tiny" / "1"), "--data", str(wearer_tree), "--subject", "AB07", "--seconds", "80.7"],
    }
    old = tmp_path / "old" / "1"  # a version exported before folders kept their checkpoint
    shutil.copytree(repo / "tiny" / "1", old)
    document = json.loads((old / "manifest.json").read_text())
    del document["checkpoint"]
    (old / "manifest.json").write_text(json.dumps(document))
    cases["lists no checkpoint"] = [str(old), "--data", str(wearer_tree), "--subject", "AB07"]
    for expected, args in cases.items():
        result = kneecast("adapt", *QUICK, "--out", str(out), *args, check=False)  # the case's flags last: they win
        assert result.returncode != 0 and expected in result.stderr and "Traceback" not in result.stderr, (expected, result.stderr)
    assert not out.parent.exists()
