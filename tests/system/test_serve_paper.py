"""The serve-the-paper-preset chain (loadtest/serve_paper.py) end to end at a tiny size: `kneecast
train`, `kneecast export` into a repository of its own, `kneecast loadtest` starting `kneecast serve`
on it with 1 and 2 sessions at 1 kHz / stride 10."""

from __future__ import annotations

import json

from kneecast.loadtest.serve_paper import MODEL_NAME, run
from kneecast.manifest import load_manifest


def test_train_export_serve_and_loadtest_chain(tmp_path):
    rows = run(tmp_path, preset="compact", variant="int8", sessions=(1, 2), duration_s=2.0, minutes=0.25,
               train_windows=64, eval_stride=20, threads=1)
    manifest = load_manifest(tmp_path / "models" / MODEL_NAME / "1" / "manifest.json")
    assert manifest.preset == "compact" and set(manifest.files) == {"fp32", "int8"} and manifest.parity.max_abs_diff_deg <= 1e-3
    assert [r["sessions"] for r in rows] == [1, 2]
    for n, row in zip((1, 2), rows):
        report = json.loads((tmp_path / f"loadtest-{n}" / "loadtest.json").read_text())
        assert report["config"]["stride"] == 10 and report["config"]["rate_hz"] == 1000
        assert row["errors"] == {} and row["delivered"] > 0.5 and row["p50"] > 0
    assert "| 2 |" in (tmp_path / "serve_paper.md").read_text()
