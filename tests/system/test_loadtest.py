"""`kneecast loadtest`: a short real run (2 sessions, 3 s, its own server on 127.0.0.1) and a tiny
sweep, whose reports parse and hold what the issue asks; plus the pieces the figures rest on
(pre-encoded frame messages, histogram_quantile over buckets)."""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from kneecast.cli import main as kneecast
from kneecast.loadtest.server_metrics import bucket_quantile
from kneecast.loadtest.load_generator import FramePayloads, LoadConfig
from tests.common import MODELS, require_models



@pytest.fixture(scope="module")
def server_args() -> str:
    require_models()
    return f"--model-repository {MODELS} --warmup-runs 2"


def test_short_loadtest_reports(server_args, tmp_path, capsys):
    assert kneecast(["loadtest", "--sessions", "2", "--duration", "3", "--out", str(tmp_path),
                     "--server-args", server_args]) == 0
    assert "| 2 |" in capsys.readouterr().out
    report = json.loads((tmp_path / "loadtest.json").read_text())
    assert report["config"]["sessions"] == 2 and report["frames_sent"] == 2 * 3000
    assert report["expected_forecasts"] == 2 * ((3000 - 128) // 10 + 1)
    assert 0 < report["forecasts"] <= report["expected_forecasts"]
    assert report["missing_forecasts"] == report["expected_forecasts"] - report["forecasts"]
    lat = report["latency_ms"]
    assert lat["count"] == report["forecasts"] and 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["p99.9"] <= lat["max"]
    assert report["errors"] == {}
    server = report["server_metrics"]
    assert server["counters"]["kneecast_frames_received_total"] == 6000
    assert server["histograms"]["kneecast_end_to_end_seconds"]["count"] == report["forecasts"]
    assert report["server_cpu"]["cores_used"] > 0 and report["machine"]["cores"] >= 1
    if Path("/proc/stat").exists():  # the share of the machine's CPU time the hypervisor took during the run
        assert 0.0 <= report["host_steal"] <= 1.0
    per = report["server_cpu_ms_per_forecast"]  # the event loop's share is measured apart from the engine's threads
    assert per["event_loop"] > 0 and per["other_threads"] > 0
    assert per["total"] == pytest.approx(per["event_loop"] + per["other_threads"])
    assert per["total"] == pytest.approx(1e3 * report["server_cpu"]["cpu_seconds"] / report["forecasts"])
    assert report["served"]["focalgatednet/1"]["chosen"] == "onnxruntime fp32"  # what computed the forecasts, pinned or chosen
    markdown = (tmp_path / "loadtest.md").read_text()
    assert "| sessions | p50 ms |" in markdown and "kneecast_inference_seconds" in markdown
    machine = report["machine"]  # named beyond its model name, which a VM can reduce to "AMD EPYC"
    if Path("/proc/cpuinfo").exists():
        assert re.fullmatch(r"family \d+ model \d+", machine["cpu_family_model"]), machine
        assert f"on {machine['cpu_model']} ({machine['cpu_family_model']}; " in markdown.splitlines()[0]
        assert set(machine["cpu_flags"]) <= set(open("/proc/cpuinfo").read().split())
    assert "server CPU ms / forecast (loop + other)" in markdown
    assert (tmp_path / "loadtest.png").stat().st_size > 10_000


def test_tiny_sweep_reports(server_args, tmp_path):
    assert kneecast(["loadtest", "--sweep", "--max-sessions", "2", "--duration", "3", "--budget-ms", "1000",
                     "--out", str(tmp_path), "--server-args", server_args]) == 0
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    assert [level["config"]["sessions"] for level in sweep["levels"]] == [1, 2]
    assert sweep["max_sessions_within_budget"] == max(l["config"]["sessions"] for l in sweep["levels"] if l["holds"])
    assert "Maximum sessions holding the budget" in (tmp_path / "sweep.md").read_text()
    assert (tmp_path / "sweep.png").exists()


def test_sweep_runs_the_levels_asked_for_in_order(server_args, tmp_path):
    assert kneecast(["loadtest", "--sweep", "--levels", "3,1", "--duration", "1", "--budget-ms", "60000",
                     "--out", str(tmp_path), "--server-args", server_args]) == 0
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    assert [level["config"]["sessions"] for level in sweep["levels"]][:1] == [1]  # sorted: 1 before 3
    assert sweep["max_sessions_tried"] == 3
    assert all(level["server_cpu_ms_per_forecast"]["total"] > 0 for level in sweep["levels"])


@pytest.mark.parametrize("levels", ["0,2", "two"])
def test_sweep_refuses_bad_levels(levels, tmp_path):
    with pytest.raises(SystemExit, match="--levels must be"):
        kneecast(["loadtest", "--sweep", "--levels", levels, "--out", str(tmp_path)])


def test_sweep_stops_at_the_first_level_over_budget_after_its_retry(server_args, tmp_path):
    assert kneecast(["loadtest", "--sweep", "--max-sessions", "4", "--duration", "1", "--budget-ms", "0.001",
                     "--out", str(tmp_path), "--server-args", server_args]) == 0
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    assert [level["config"]["sessions"] for level in sweep["levels"]] == [1]
    assert [a["holds"] for a in sweep["levels"][0]["attempts"]] == [False, False]
    assert sweep["max_sessions_within_budget"] == 0


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_payloads_carry_the_schedule_seq_and_the_frames(encoding):
    frames = np.arange(35 * 3, dtype=np.float32).reshape(35, 3)
    payloads = FramePayloads(frames, chunk=10, encoding=encoding)
    message = payloads.message(4)  # slot 4 % 3 = 1: frames 10..19, seq 40
    if encoding == "binary":
        seq, n = struct.unpack_from("<QI", message)
        data = np.frombuffer(message[12:], dtype="<f4").reshape(n, 3)
    else:
        body = json.loads(message)
        seq, data = body["seq"], np.asarray(body["data"], dtype=np.float32)
        assert body["type"] == "frames"
    assert seq == 40 and np.array_equal(data, frames[10:20])


def test_bucket_quantile_matches_prometheus():
    # 10 observations in (0, 1], 10 in (1, 2]: the median is the top of the first bucket,
    # the 75th percentile half-way through the second.
    buckets = {1.0: 10.0, 2.0: 20.0, float("inf"): 20.0}
    assert bucket_quantile(0.5, buckets) == pytest.approx(1.0)
    assert bucket_quantile(0.75, buckets) == pytest.approx(1.5)
    assert bucket_quantile(0.5, {1.0: 0.0, float("inf"): 0.0}) is None


def test_config_rejects_nonsense():
    with pytest.raises(ValueError):
        LoadConfig(url="ws://127.0.0.1:1/v1/stream", sessions=0)
    with pytest.raises(ValueError):
        LoadConfig(url="ws://127.0.0.1:1/v1/stream", encoding="xml")


def test_frames_cost_reports_server_cpu_per_encoding_and_stride(server_args, tmp_path):
    assert kneecast(["loadtest", "--frames-cost", "--frames", "9000", "--out", str(tmp_path),
                     "--server-args", server_args]) == 0
    report = json.loads((tmp_path / "frame_cost.json").read_text())
    rows = {(r["encoding"], r["stride"]): r for r in report["results"]}
    assert set(rows) == {(e, s) for e in ("json", "binary") for s in (10_000, 10)}
    for r in rows.values():
        assert r["frames"] == 9000 and r["server_cpu_ms_per_1000_frames"] > 0 and r["frames_per_s"] > 0
        assert r["server_cpu"]["pid"] == report["results"][0]["server_cpu"]["pid"]  # one server for every row
    for encoding in ("json", "binary"):  # stride 10 forecasts (most windows replaced as stale); 10000 at most once
        assert rows[(encoding, 10)]["predictions"] >= 1 and rows[(encoding, 10_000)]["predictions"] <= 1
    assert "| binary | 10 | 9000 |" in (tmp_path / "frame_cost.md").read_text()


def test_frames_cost_refuses_a_url(tmp_path):
    with pytest.raises(SystemExit, match="starts its own server"):
        kneecast(["loadtest", "--frames-cost", "--url", "ws://127.0.0.1:1/v1/stream", "--out", str(tmp_path)])


def test_aligned_sessions_start_on_the_same_clock(server_args, tmp_path):
    assert kneecast(["loadtest", "--sessions", "2", "--duration", "1", "--aligned", "--out", str(tmp_path),
                     "--server-args", server_args]) == 0
    report = json.loads((tmp_path / "loadtest.json").read_text())
    assert report["config"]["aligned"] is True and report["errors"] == {} and report["forecasts"] > 0


