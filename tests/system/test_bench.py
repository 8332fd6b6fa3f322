"""`kneecast bench` with a few runs: the paper preset and the bundled model side by side, every
variant timed, ratios to PyTorch eager, a verdict against 2.98 ms; JSON and Markdown parse."""

from __future__ import annotations

import json

import pytest

from kneecast.cli import main as kneecast
from tests.common import MODELS, require_models



def test_short_bench_reports(tmp_path, capsys):
    require_models()
    assert kneecast(["bench", "--runs", "4", "--warmup", "1", "--batch-runs", "1", "--models", str(MODELS),
                     "--out", str(tmp_path)]) == 0
    assert "Verdict:" in capsys.readouterr().out
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["threads"] == 2 and report["paper_claim_ms"] == 2.98 and report["machine"]["cpu_model"]
    rows = report["results"]
    runtimes = {(r["model"].split(" ")[0], r["runtime"].split(" (")[0]) for r in rows}
    for model in ("paper", "bundled"):
        for runtime in ("pytorch eager fp32", "pytorch eager fp32, 1 thread", "onnxruntime fp32", "onnxruntime int8"):
            assert (model, runtime) in runtimes
    for r in rows:
        assert r["runs"] == 4 and 0 < r["p50_ms"] <= r["p99_ms"] and r["batch8_windows_per_s"] > 0
        if r["runtime"].split(" (")[0] == "pytorch eager fp32":  # the baseline, threads = 2
            assert r["p50_ratio_to_eager"] == 1.0 and r["p99_ratio_to_eager"] == 1.0
    assert "2.98 ms" in report["verdict"]
    # Served or not, the floor at its precision: the model's own matrix products alone, FLOPs from the graph.
    assert set(report["gemm_peaks_flops"]) >= {"fp32", "int8"} and "floor" in report["verdict"]
    assert "matrix products alone" in report["floor"]["what"] and set(report["floor"]["kernels"]) >= {"fp32", "int8"}
    assert {r["model"] for r in rows} == set(report["floor"]["ms"])
    assert report["provenance"]["command"].startswith("kneecast bench --runs 4") and report["provenance"]["cpu"]
    for r in rows:
        assert isinstance(r["served"], bool) and r["floor_ms"] > 0 and r["p50_ratio_to_floor"] > 0
        assert r["served"] == (r["runtime"] in ("onnxruntime fp32", "onnxruntime int8 (static)") or r["runtime"].startswith("openvino ")
                               and "NNCF" not in r["runtime"])
    paper_gflop = {r["gflop_per_window"] for r in rows if r["model"].startswith("paper")}
    assert len(paper_gflop) == 1 and 6.1 < paper_gflop.pop() < 6.3  # the 6.21 GFLOP per window
    peers = {r["runtime"] for r in rows if not r["served"]}
    assert {"onnxruntime fp32, transformer optimizer", "onnxruntime dynamic int8 (batch-dependent)"} <= peers
    markdown = (tmp_path / "bench.md").read_text()
    assert "| min ms | p50 / eager | p99 / eager |" in markdown and markdown.count("| onnxruntime int8") == 2


def test_bench_by_batch_size_and_zoo_architecture(tmp_path):
    require_models()
    assert kneecast(["bench", "--runs", "2", "--warmup", "1", "--batch-runs", "2", "--batches", "1,2",
                     "--arch", "transformer", "--threads", "1", "--models", str(MODELS), "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "bench.json").read_text())
    assert report["batches"] == [1, 2] and report["threads"] == 1
    rows = report["results"]
    for r in rows:
        assert set(r["ms_per_window_by_batch"]) == {"1", "2"} and min(r["ms_per_window_by_batch"].values()) > 0
        assert r["batch8_windows_per_s"] is None and r["params"] > 0
    transformer = [r for r in rows if r["model"].startswith("transformer compact preset")]
    assert [r["runtime"] for r in transformer] == ["pytorch eager fp32", "onnxruntime fp32"]  # 1 thread: no extra row
    assert "| ms/window @1 | ms/window @2 |" in (tmp_path / "bench.md").read_text()


@pytest.mark.parametrize("argv, message", [(["--batches", "1,x"], "comma-separated integers"),
                                           (["--batches", "0"], "must be >= 1"),
                                           (["--arch", "nonesuch"], "unknown --arch nonesuch")])
def test_bench_refuses_bad_options(tmp_path, argv, message):
    with pytest.raises(SystemExit, match=message):
        kneecast(["bench", *argv, "--out", str(tmp_path)])
