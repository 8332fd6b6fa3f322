"""`kneecast loadtest`: one measured run, or a sweep over session counts, with reports.

A measured run = scrape /metrics, start the server CPU meter, run the open-loop load
(`load_generator`), scrape again; the report holds the client's histogram, the server's histograms
and counters over exactly that interval, and the server's CPU use.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
from pathlib import Path

from kneecast.clients.http import http_base, models
from kneecast.loadtest import report, server_metrics
from kneecast.loadtest.load_generator import LoadConfig, Phase, frame_data, run_load
from kneecast.loadtest.server_process import CLOCK_TICKS, CpuMeter, ServerProcess, machine_cpu_ticks, steal_fraction

# A sweep level "holds" only if it also delivers nearly every forecast: a server that drops most
# windows as stale would otherwise look fast.
MIN_DELIVERED = 0.99


def event_loop_runner():
    """uvloop when installed (uvicorn[standard] brings it): the load generator shares the cores with
    the server, so its own overhead should be as small as possible."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run
    return uvloop.run


def main_thread_cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process's main thread alone: the server's event loop (uvicorn runs
    it there), apart from the engine's worker threads and onnxruntime's."""
    with open(f"/proc/{pid}/task/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def cpu_per_forecast(cpu: dict, event_loop_s: float, forecasts: int) -> dict:
    """Server CPU ms per forecast delivered, split event loop / other threads: a ratio that holds up on busy cores, where latency does not (each forecast's
    share of the frames it needed included)."""
    per = 1e3 / max(1, forecasts)
    return {"total": cpu["cpu_seconds"] * per, "event_loop": event_loop_s * per,
            "other_threads": (cpu["cpu_seconds"] - event_loop_s) * per}


def measure(config: LoadConfig, frames, server_pid: int | None, start_at: float | None = None, phases: list[Phase] = ()) -> dict:
    """One run against `config.url`; `server_pid` (when local) adds its CPU use, in cores and per
    forecast. The load generator's own CPU use is reported too, since on one machine it competes
    with the server. `start_at` and `phases`: as `load_generator.run_load`."""
    base = http_base(config.url)
    before = server_metrics.scrape(base, config.token)
    meter = CpuMeter(server_pid) if server_pid else None
    own = CpuMeter(os.getpid())
    if meter:
        loop0 = main_thread_cpu_seconds(server_pid)
        meter.start()
    own.start()
    ticks = machine_cpu_ticks()
    result = event_loop_runner()(run_load(config, frames, start_at, phases))
    result["host_steal"] = steal_fraction(ticks, machine_cpu_ticks())
    client_cpu = own.stop()
    cpu = meter.stop() if meter else None
    after = server_metrics.scrape(base, config.token)
    result["server_metrics"] = server_metrics.difference(before, after)
    result["server_cpu"] = cpu
    if meter:
        loop_s = main_thread_cpu_seconds(server_pid) - loop0
        result["server_cpu_ms_per_forecast"] = cpu_per_forecast(cpu, loop_s, result["forecasts"])
    result["client_cpu"] = client_cpu
    result["machine"] = report.machine()
    result["served"] = served_runtimes(config.url, config.token)
    return result


def served_runtimes(url: str, token: str | None) -> dict[str, dict | None]:
    """What computed the forecasts, per served model ("NAME/VERSION": /v1/models' `runtime`): with
    `--runtime auto` the server chooses at start, so the run must say what it chose."""
    from kneecast.clients.http import models

    return {f"{m['name']}/{m['version']}": m.get("runtime") for m in models(url, token=token)}


@contextlib.contextmanager
def target(url: str | None, out_dir: Path, server_args: list[str]):
    """(ws url, server pid or None): the given URL, or a fresh server subprocess on 127.0.0.1."""
    if url:
        yield url, None
        return
    with ServerProcess(extra_args=server_args, log_path=out_dir / "server.log") as server:
        yield server.ws_url, server.pid


def stream_frames(url: str, token: str | None):
    """Synthetic frames with the served model's channel count."""
    manifest = models(url, token=token)[0]["manifest"]
    return frame_data(len(manifest["channels"]))


def write_run(result: dict, out_dir: Path, name: str = "loadtest") -> dict:
    """JSON + Markdown + PNG of one run; returns the JSON-able report."""
    histogram = result.pop("_histogram")
    report.write_json(result, out_dir / f"{name}.json")
    (out_dir / f"{name}.md").write_text(report.run_markdown(result))
    c = result["config"]
    report.latency_plot([(f"{c['sessions']} session(s)", histogram)], out_dir / f"{name}.png",
                        f"kneecast load test: {c['sessions']} x {c['rate_hz']:g} Hz, stride {c['stride']}, {c['encoding']}")
    return result


def loadtest(config: LoadConfig, out_dir: Path, url: str | None, server_args: list[str]) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    with target(url, out_dir, server_args) as (ws_url, pid):
        config = dataclasses.replace(config, url=ws_url)
        result = measure(config, stream_frames(ws_url, config.token), pid)
    return write_run(result, out_dir)


def doubling(max_sessions: int) -> list[int]:
    """The default sweep levels: 1, 2, 4, ... up to max_sessions."""
    return [1 << i for i in range(max_sessions.bit_length()) if 1 << i <= max_sessions]


def sweep(config: LoadConfig, out_dir: Path, url: str | None, server_args: list[str], budget_ms: float,
          max_sessions: int, retries: int = 1, levels_to_try: list[int] | None = None) -> dict:
    """Session counts `levels_to_try` in increasing order (default 1, 2, 4, ... up to `max_sessions`)
    on one server until a level fails the budget. A failing level is run again up to `retries` times
    (the best run counts), so that one burst of background load on a shared machine is not mistaken
    for saturation; every run is reported."""
    out_dir.mkdir(parents=True, exist_ok=True)
    levels, histograms = [], []
    with target(url, out_dir, server_args) as (ws_url, pid):
        frames = stream_frames(ws_url, config.token)
        for sessions in sorted(levels_to_try or doubling(max_sessions)):
            level_config = dataclasses.replace(config, url=ws_url, sessions=sessions)
            runs = []
            for attempt in range(1 + retries):
                result = measure(level_config, frames, pid)
                result["holds"] = holds(result, budget_ms)
                result["attempt"] = attempt + 1
                runs.append(result)
                print(f"sweep: {sessions:3d} sessions  p50 {report.fmt(result['latency_ms']['p50'])} ms  "
                      f"p99 {report.fmt(result['latency_ms']['p99'])} ms  delivered {delivered(result):.1%}  "
                      f"{'holds' if result['holds'] else 'FAILS'}", flush=True)
                if result["holds"]:
                    break
            best = min(runs, key=lambda r: (not r["holds"], r["latency_ms"]["p99"] or float("inf")))
            histograms.append((f"{sessions} session(s)", best.pop("_histogram")))
            for r in runs:
                r.pop("_histogram", None)
            best["attempts"] = [{"p50": r["latency_ms"]["p50"], "p99": r["latency_ms"]["p99"], "holds": r["holds"]}
                                for r in runs]
            levels.append(best)
            if not best["holds"]:
                break
    held = [level["config"]["sessions"] for level in levels if level["holds"]]
    result = {"budget_ms": budget_ms, "min_delivered": MIN_DELIVERED,
              "max_sessions_tried": max(levels_to_try) if levels_to_try else max_sessions,
              "retries": retries, "max_sessions_within_budget": max(held) if held else 0,
              "machine": report.machine(), "levels": levels}
    report.write_json(result, out_dir / "sweep.json")
    (out_dir / "sweep.md").write_text(report.sweep_markdown(result))
    report.latency_plot(histograms, out_dir / "sweep.png", f"kneecast sweep: p99 budget {budget_ms:g} ms")
    return result


def delivered(result: dict) -> float:
    return result["forecasts"] / max(1, result["expected_forecasts"])


def holds(result: dict, budget_ms: float) -> bool:
    p99 = result["latency_ms"]["p99"]
    return bool(p99 is not None and p99 <= budget_ms and delivered(result) >= MIN_DELIVERED and not result["errors"])
