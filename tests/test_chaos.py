"""`kneecast loadtest --chaos`: a short run (2 healthy sessions, 8 s of the hostile mix, after a 2 s
baseline) against its own server; the report holds what the issue asks, and the hostile actors
really reached the server (each one's error or close code is there). No speed is asserted: the
goals' values are figures, only `internal_errors` and readiness are pass/fail here."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from kneecast.cli import main as kneecast
from kneecast.loadtest.chaos import DEFAULT_MIX, parse_mix

REPO = Path(__file__).resolve().parent.parent
MODELS = Path(os.environ.get("KNEECAST_TEST_MODELS", REPO / "models"))


def test_short_chaos_run_reports_healthy_sessions_errors_memory_and_readiness(tmp_path, capsys):
    if not (MODELS / "focalgatednet").is_dir():
        pytest.skip(f"no model repository at {MODELS} (set KNEECAST_TEST_MODELS)")
    assert kneecast(["loadtest", "--chaos", "--sessions", "2", "--duration", "8", "--baseline-duration", "2",
                     "--sample-interval", "0.5", "--out", str(tmp_path),
                     "--server-args", f"--model-repository {MODELS} --warmup-runs 2 --idle-timeout-s 3"]) == 0
    assert "| with the hostile mix |" in capsys.readouterr().out
    result = json.loads((tmp_path / "chaos.json").read_text())
    assert result["mix"] == DEFAULT_MIX and result["baseline"]["config"]["duration_s"] == 2
    # healthy sessions: measured as `loadtest` measures them, untouched by the mix
    assert result["errors"] == {} and 0 < result["forecasts"] <= result["expected_forecasts"]
    assert result["frames_sent"] == 2 * 8000
    # every actor reached the server: its own code, as the server counted it and as the actor saw it
    server_codes = result["errors_by_code"]["server"]
    for code in ("invalid_json", "unknown_message_type", "invalid_message", "wrong_channel_count", "non_finite"):
        assert server_codes.get(code, 0) > 0, code
        assert result["hostile"]["codes"].get(code, 0) > 0, code
    # oversize messages: refused unread, counted by the server, seen by the actor as the 1009 close
    assert server_codes.get("message_too_large", 0) > 0 and result["hostile"]["closes"].get("1009", 0) > 0
    assert result["hostile"]["connections"] > 50  # the session floods
    assert server_codes.get("idle_timeout", 0) > 0  # the half-open WebSockets were reclaimed
    # no internal error, ready throughout, memory and fds sampled
    assert result["internal_errors"] == {"server_counters": 0, "seen_by_clients": 0, "server_log_tracebacks": 0, "total": 0}
    assert result["ready_fraction"] == 1.0 and result["goals"]["ready_throughout"]["met"]
    samples = result["samples"]
    assert len(samples) >= 8 and all(s["rss_mib"] > 10 and s["open_fds"] > 3 for s in samples)
    assert result["rss_growth"] is not None and set(result["goals"]) == {
        "internal_errors", "rss_growth_after_warmup", "healthy_p99_over_baseline", "healthy_delivered", "ready_throughout"}
    markdown = (tmp_path / "chaos.md").read_text()
    assert "| baseline (healthy alone) |" in markdown and "| goal | value | limit | met |" in markdown
    assert (tmp_path / "chaos.png").stat().st_size > 10_000 and (tmp_path / "chaos-server.png").stat().st_size > 10_000


def test_mix_parses_and_refuses_unknown_actors():
    assert parse_mix("nan=3,half_open=0") == {"nan": 3, "half_open": 0}
    assert parse_mix(None) == DEFAULT_MIX
    with pytest.raises(ValueError, match="'teleport=1'.*slow_reader"):
        parse_mix("teleport=1")
    with pytest.raises(ValueError, match="'nan'"):
        parse_mix("nan")


def test_actor_cost_measures_each_actor_alone_on_a_fresh_server(tmp_path, capsys):
    if not (MODELS / "focalgatednet").is_dir():
        pytest.skip(f"no model repository at {MODELS} (set KNEECAST_TEST_MODELS)")
    assert kneecast(["loadtest", "--chaos", "--actor-cost", "--duration", "2", "--mix", "garbage=1,oversize=1,half_open=0",
                     "--out", str(tmp_path), "--server-args", f"--model-repository {MODELS} --warmup-runs 1"]) == 0
    assert "| oversize | 1 |" in capsys.readouterr().out
    rows = {row["actor"]: row for row in json.loads((tmp_path / "actor-cost.json").read_text())["actors"]}
    assert set(rows) == {"garbage", "oversize"}  # an actor at count 0 is not run
    assert all(row["server_cores"] > 0 and row["connections"] > 0 for row in rows.values())
    assert rows["oversize"]["closes"].get("1009", 0) > 0 and rows["garbage"]["codes"].get("invalid_json", 0) > 0
