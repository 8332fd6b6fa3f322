"""`kneecast loadtest --chaos`: a short run (2 healthy sessions, 8 s of the hostile mix alternating
with 2 s of baseline in two cycles) against its own server; the report holds what the issue asks, and
the hostile actors really reached the server (each one's error or close code is there). No speed is
asserted: the goals' values are figures, only `internal_errors` and readiness are pass/fail here."""

from __future__ import annotations

import json
import multiprocessing
import os
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest

from kneecast.cli import main as kneecast
from kneecast.loadtest.chaos import (
    DEFAULT_MIX, Hostile, lower_this_process, newcomer_figures, newcomer_slots, parse_hostile_priority, parse_mix, plan, server_plot,
)
from kneecast.loadtest.load_generator import Phase, PhaseTally, Timeline
from tests.common import MODELS, require_models



def test_short_chaos_run_reports_healthy_sessions_errors_memory_and_readiness(tmp_path, capsys):
    require_models()
    assert kneecast(["loadtest", "--chaos", "--sessions", "2", "--duration", "8", "--baseline-duration", "2", "--cycles", "2",
                     "--sample-interval", "0.5", "--newcomers", "--out", str(tmp_path),
                     "--server-args", f"--model-repository {MODELS} --warmup-runs 2 --idle-timeout-s 3"]) == 0
    assert "| with the hostile mix |" in capsys.readouterr().out
    result = json.loads((tmp_path / "chaos.json").read_text())
    # two cycles of 1 s alone (the second counted from 0.25 s on, as the mix's connections close) and 4 s with the mix
    assert result["mix"] == DEFAULT_MIX and result["baseline"]["config"]["duration_s"] == 1.75
    assert result["config"]["duration_s"] == 8 and result["mix_windows_s"] == [[1.0, 5.0], [6.0, 10.0]]
    assert [row["cycle"] for row in result["cycles"]] == [1, 2] and all(row["ratio"] > 0 for row in result["cycles"])
    # healthy sessions: measured as `loadtest` measures them, throughout; the phases' forecasts add up
    assert result["errors"] == {} and 0 < result["forecasts"] <= result["expected_forecasts"]
    assert result["frames_sent"] == 2 * 10_000
    assert result["expected_forecasts"] == sum(result["phases"][f"mix-{i}"]["expected_forecasts"] for i in (1, 2)) > 0
    assert result["baseline"]["forecasts"] == sum(result["phases"][f"quiet-{i}"]["forecasts"] for i in (1, 2)) > 0
    assert result["server_cpu"]["cores_used"] > 0 and result["baseline"]["server_cpu"]["sampled_seconds"] > 0  # CPU per phase
    for figures in (result, result["baseline"]):  # each forecast's latency split: in the server and outside it
        assert figures["in_server_ms"]["count"] == figures["outside_server_ms"]["count"] == figures["latency_ms"]["count"] > 0
    if Path("/proc/stat").exists():  # what the hypervisor took, over the mix phases and in each cycle's
        mix_steals = [result["host_steal"]] + [row["mix_host_steal"] for row in result["cycles"]]
        assert all(0.0 <= steal <= 1.0 for steal in mix_steals), mix_steals
        quiet_steals = [result["baseline"]["host_steal"]] + [row["quiet_host_steal"] for row in result["cycles"]]
        assert all(steal is None or 0.0 <= steal <= 1.0 for steal in quiet_steals), quiet_steals  # None: no 0.5 s sample fit
    # every actor reached the server: its own code, as the server counted it and as the actor saw it
    server_codes = result["errors_by_code"]["server"]
    for code in ("invalid_json", "unknown_message_type", "invalid_message", "wrong_channel_count", "non_finite"):
        assert server_codes.get(code, 0) > 0, code
        assert result["hostile"]["codes"].get(code, 0) > 0, code
    # oversize messages: refused unread, counted by the server, seen by the actor as the 1009 close
    assert server_codes.get("message_too_large", 0) > 0 and result["hostile"]["closes"].get("1009", 0) > 0
    assert result["hostile"]["connections"] > 50  # the session floods
    # the mix stands for attackers on other machines: its process ran under SCHED_IDLE (as it saw itself)
    assert result["hostile_priority"] == "idle" and result["hostile"]["policy"] == "idle"
    assert "(its process under SCHED_IDLE)" in (tmp_path / "chaos.md").read_text()
    assert server_codes.get("idle_timeout", 0) > 0  # the half-open WebSockets were reclaimed
    # a legitimate newcomer in each mix phase (3 s from 1 s in): forecast on probation beside the mix
    newcomers = result["newcomers"]
    assert newcomers["sessions"] == 2 and newcomers["errors"] == {} and newcomers["after"]["p99_ms"] == []
    assert 0 < newcomers["first"]["forecasts"] <= newcomers["first"]["expected_forecasts"] == 2 * ((3000 - 128) // 10 + 1)
    assert len(newcomers["first"]["p99_ms"]) == 2 and "Newcomers: 2 legitimate sessions" in (tmp_path / "chaos.md").read_text()
    # no internal error, ready throughout, memory and fds sampled
    assert result["internal_errors"] == {"server_counters": 0, "seen_by_clients": 0, "server_log_tracebacks": 0, "total": 0}
    assert result["ready_fraction"] == 1.0 and result["goals"]["ready_throughout"]["met"]
    samples = result["samples"]
    assert len(samples) >= 8 and all(s["rss_mib"] > 10 and s["open_fds"] > 3 for s in samples)
    assert result["rss_growth"] is not None and set(result["goals"]) == {
        "internal_errors", "rss_growth_after_warmup", "healthy_p99_over_baseline", "healthy_delivered", "ready_throughout"}
    markdown = (tmp_path / "chaos.md").read_text()
    assert "| baseline (healthy alone) |" in markdown and "| goal | value | limit | met |" in markdown
    assert "| in the server |" in markdown and "| outside the server |" in markdown
    for table in markdown.split("\n\n"):  # every row of a table has as many cells as its header
        rows = [line for line in table.splitlines() if line.startswith("|")]
        assert len({row.count("|") for row in rows}) <= 1, table
    assert (tmp_path / "chaos.png").stat().st_size > 10_000 and (tmp_path / "chaos-server.png").stat().st_size > 10_000


def test_the_plan_alternates_quiet_and_mix_phases_and_lets_the_mix_settle():
    phases = plan(100.0, baseline_s=30.0, mix_s=120.0, cycles=2)
    assert [(p.name, p.start, p.end) for p in phases] == [
        ("quiet-1", 100.0, 115.0), ("mix-1", 115.0, 175.0), ("quiet-2", 178.0, 190.0), ("mix-2", 190.0, 250.0)]
    assert [p.name for p in plan(0.0, baseline_s=0.0, mix_s=10.0, cycles=1)] == ["mix-1"]  # no baseline
    assert plan(0.0, baseline_s=2.0, mix_s=2.0, cycles=2)[2].start == 2.25  # a short quiet phase loses a quarter at most


def test_a_newcomer_connects_a_quarter_into_each_mix_phase_for_what_is_left_of_it_or_8_s():
    assert newcomer_slots(plan(0.0, 2.0, 8.0, cycles=2)) == [(2.0, 3.0), (7.0, 3.0)]  # mix phases [1, 5] and [6, 10]
    soak = newcomer_slots(plan(0.0, 150.0, 600.0, cycles=10))  # mix phases of 60 s, the first from 15 s
    assert len(soak) == 10 and soak[0] == (30.0, 8.0) and soak[1] == (105.0, 8.0)


def test_newcomer_figures_sum_each_part_over_the_newcomers():
    def part(forecasts: int, expected: int, p99: float) -> dict:
        return {"forecasts": forecasts, "expected_forecasts": expected, "latency_ms": {"p99": p99}}

    rows = [{"errors": {}, "first": part(480, 488, 9.0), "after": part(300, 300, 7.0)},
            {"errors": {"too_many_sessions": 1}, "first": part(0, 0, None)}]  # refused: no forecast expected of it
    figures = newcomer_figures(rows)
    assert figures["sessions"] == 2 and figures["errors"] == {"too_many_sessions": 1}
    assert figures["first"] == {"forecasts": 480, "expected_forecasts": 488, "delivered": 480 / 488, "p99_ms": [9.0, None]}
    assert figures["after"] == {"forecasts": 300, "expected_forecasts": 300, "delivered": 1.0, "p99_ms": [7.0]}


def test_the_mix_runs_only_inside_its_windows():
    now = time.monotonic()
    hostile = Hostile("ws://127.0.0.1:1/v1/stream", None, 40, 1024, [(now - 1.0, now + 1.0), (now + 5.0, now + 6.0)])
    assert hostile.running() and now + 0.9 < hostile.until <= now + 1.0
    hostile.windows = [(now - 2.0, now - 1.0), (now + 5.0, now + 6.0)]  # between two windows
    assert not hostile.running() and hostile.until == 0.0


def test_a_timeline_tallies_each_instant_in_its_phase():
    timeline = Timeline([Phase("mix-1", 10.0, 20.0), Phase("quiet-1", 0.0, 10.0), Phase("quiet-2", 23.0, 25.0)])
    assert timeline.at(0.0) is timeline.tallies["quiet-1"] and timeline.at(9.999) is timeline.tallies["quiet-1"]
    assert timeline.at(10.0) is timeline.tallies["mix-1"]
    assert timeline.at(-0.1) is None and timeline.at(21.0) is None and timeline.at(25.0) is None  # outside, settling


def test_a_phase_splits_each_latency_into_the_servers_part_and_the_rest():
    tally = PhaseTally()
    tally.record(5000, 3.0, stale_replaced=1)  # 5 ms end to end, 3 of them in the server
    tally.record(800, 0.5, stale_replaced=0)
    summary = tally.summary(1.0)
    assert summary["latency_ms"]["count"] == tally.forecasts == 2 and tally.stale_replaced == 1
    assert summary["in_server_ms"]["count"] == summary["outside_server_ms"]["count"] == 2
    assert summary["in_server_ms"]["max"] == pytest.approx(3.0, rel=0.01)
    assert summary["outside_server_ms"]["max"] == pytest.approx(2.0, rel=0.01)


def test_the_hostile_priority_is_idle_or_a_nice_increment():
    assert [parse_hostile_priority(text) for text in ("idle", "0", "19")] == ["idle", 0, 19]
    for bad in ("20", "-1", "low", ""):
        with pytest.raises(ValueError, match="--hostile-priority"):
            parse_hostile_priority(bad)


def test_a_process_lowered_to_a_nice_increment_reports_it():
    """The nice path of the mix's process, run in a child so the test's own priority is untouched."""
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        assert pool.submit(lower_this_process, 5).result() == {"policy": "normal", "niceness": min(19, os.nice(0) + 5)}


def test_mix_parses_and_refuses_unknown_actors():
    assert parse_mix("nan=3,half_open=0") == {"nan": 3, "half_open": 0}
    assert parse_mix(None) == DEFAULT_MIX
    with pytest.raises(ValueError, match="'teleport=1'.*slow_reader"):
        parse_mix("teleport=1")
    with pytest.raises(ValueError, match="'nan'"):
        parse_mix("nan")


def test_actor_cost_measures_each_actor_alone_on_a_fresh_server(tmp_path, capsys):
    require_models()
    assert kneecast(["loadtest", "--chaos", "--actor-cost", "--duration", "2", "--mix", "garbage=1,oversize=1,half_open=0",
                     "--out", str(tmp_path), "--server-args", f"--model-repository {MODELS} --warmup-runs 1"]) == 0
    assert "| oversize | 1 |" in capsys.readouterr().out
    rows = {row["actor"]: row for row in json.loads((tmp_path / "actor-cost.json").read_text())["actors"]}
    assert set(rows) == {"garbage", "oversize"}  # an actor at count 0 is not run
    assert all(row["server_cores"] > 0 and row["connections"] > 0 for row in rows.values())
    assert rows["oversize"]["closes"].get("1009", 0) > 0 and rows["garbage"]["codes"].get("invalid_json", 0) > 0


def test_the_server_plot_without_a_pid_shows_readiness(tmp_path):
    """With --url the server's pid is unknown, so there is no RSS to draw: the plot draws readiness, and
    matplotlib has a labelled line for its legend (it warned of an empty one before)."""
    samples = [{"t_s": 0.5 * k, "ready": k != 3} for k in range(10)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        server_plot(samples, [(1.0, 3.0)], tmp_path / "chaos-server.png")
    assert (tmp_path / "chaos-server.png").stat().st_size > 10_000
