"""Load-test and sweep reports: JSON (for machines), Markdown (pasted into docs/performance.md), PNG (for people)."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

from kneecast.provenance import cpu_model, cpuinfo, provenance

PERCENTILE_KEYS = ("p50", "p90", "p99", "p99.9", "max")
ISA_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8", "amx_tile")
FIGURE_COLUMNS = ("p50 ms | p90 ms | p99 ms | p99.9 ms | max ms | forecasts/s | stale replaced | missing | errors | "
                  "server CPU (cores) | server CPU ms / forecast (loop + other) | host steal")


def figure_header(first: str, *last: str) -> list[str]:
    """A table's header and alignment rows: `first`, the columns of row_markdown, then `last`."""
    names = [first, FIGURE_COLUMNS, *last]
    aligns = ["---:" if first == "sessions" else "---"] + ["---:"] * (FIGURE_COLUMNS.count("|") + 1) + [":---:"] * len(last)
    return [f"| {' | '.join(names)} |", f"|{'|'.join(aligns)}|"]


def machine() -> dict:
    """Where the figures were measured: CPU model, family and model numbers, the instruction sets the
    runtimes' kernels use, cores visible, OS. The numbers because a VM's model name can hide the
    generation: a Zen 2 and a Zen 5 both call themselves "AMD EPYC"."""
    info = cpuinfo()
    numbers = f"family {info['cpu family']} model {info['model']}" if "cpu family" in info and "model" in info else None
    return {"cpu_model": cpu_model(info), "cpu_family_model": numbers,
            "cpu_flags": [flag for flag in ISA_FLAGS if flag in info.get("flags", "").split()],
            "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}


def cpu_label(m: dict) -> str:
    """The CPU as every report names it, e.g. "AMD EPYC (family 26 model 2; avx2 avx512f avx512_vnni
    avx512_bf16; 2 cores)"."""
    details = [m.get("cpu_family_model"), " ".join(m.get("cpu_flags", [])), f"{m['cores']} cores"]
    return f"{m['cpu_model']} ({'; '.join(d for d in details if d)})"


def fmt(value, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def run_markdown(report: dict) -> str:
    c = report["config"]
    lines = [
        f"Load test: {c['sessions']} session(s) x {c['rate_hz']:g} Hz, {c['chunk']} frames/message, "
        f"stride {c['stride']}, {c['encoding']}, {c['duration_s']:g} s, on {cpu_label(report['machine'])}",
        "",
        *figure_header("sessions"),
        row_markdown(report),
        "",
        "Server's own histograms over the run (from /metrics, histogram_quantile-style):",
        "",
        "| metric | count | mean | p50 | p90 | p99 |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, h in (report.get("server_metrics") or {}).get("histograms", {}).items():
        lines.append(f"| `{name}` ({h['unit']}) | {h['count']:.0f} | {fmt(h['mean'])} | {fmt(h['p50'])} | "
                     f"{fmt(h['p90'])} | {fmt(h['p99'])} |")
    client = report.get("client_cpu") or {}
    lines += ["", f"Load generator (this process) CPU: {fmt(client.get('cores_used'))} cores; sender max lag "
                  f"behind schedule {report['max_send_lag_ms']:.1f} ms; server-reported `latency_ms.total` p50 "
                  f"{fmt(report['server_reported_total_ms']['p50'])} / p99 {fmt(report['server_reported_total_ms']['p99'])} ms."]
    counters = (report.get("server_metrics") or {}).get("counters", {})
    if counters:
        lines += ["", "Server counters (increase over the run): " +
                  ", ".join(f"`{k}` {v:g}" for k, v in sorted(counters.items()))]
    return "\n".join(lines) + "\n"


def row_markdown(report: dict) -> str:
    lat = report["latency_ms"]
    cpu = (report.get("server_cpu") or {}).get("cores_used")
    errors = sum(report["errors"].values())
    return (f"| {report['config']['sessions']} | " + " | ".join(fmt(lat[k]) for k in PERCENTILE_KEYS) +
            f" | {report['forecasts_per_s']:.0f} | {report['stale_replaced']} | {report['missing_forecasts']} "
            f"({report['missing_forecasts'] / max(1, report['expected_forecasts']):.1%}) | {errors} | {fmt(cpu)} | "
            f"{per_forecast_markdown(report.get('server_cpu_ms_per_forecast'))} | "
            f"{percent(report.get('host_steal'))} |")


def percent(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1%}"


def per_forecast_markdown(per: dict | None) -> str:
    """"total (event loop + other threads)" in ms, or n/a for a server that is not ours to measure."""
    if per is None:
        return "n/a"
    return f"{per['total']:.3f} ({per['event_loop']:.3f} + {per['other_threads']:.3f})"


def sweep_markdown(sweep: dict) -> str:
    lines = [
        f"Sweep: sessions increasing until p99 > {sweep['budget_ms']:g} ms (a level holds when p99 <= budget, "
        f">= {sweep['min_delivered']:.0%} of forecasts delivered and no errors; a failing level is rerun "
        f"{sweep['retries']} time(s), its best run shown); on {cpu_label(sweep['machine'])}",
        "",
        *figure_header("sessions", "holds"),
    ]
    for level in sweep["levels"]:
        lines.append(row_markdown(level) + (" yes |" if level["holds"] else " no |"))
    lines += ["", f"Maximum sessions holding the budget: **{sweep['max_sessions_within_budget']}**"]
    return "\n".join(lines) + "\n"


def latency_plot(histograms: list[tuple[str, object]], path: Path, title: str) -> None:
    """Two panels: the latency distribution, and the HDR percentile spectrum (log scale in 1/(1-p))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from matplotlib.ticker import FixedLocator, NullFormatter

    fig, (dist, spectrum) = plt.subplots(1, 2, figsize=(12, 4.5))
    lowest, highest = np.inf, 0.0
    for label, hist in histograms:
        if hist.get_total_count() == 0:
            continue
        values, counts = [], []
        for item in hist.get_recorded_iterator():
            values.append(item.value_iterated_to / 1000.0)
            counts.append(item.count_added_in_this_iter_step)
        values, counts = np.asarray(values), np.asarray(counts, dtype=float)
        lowest, highest = min(lowest, values.min()), max(highest, values.max())
        bins = np.geomspace(max(values.min(), 0.01), values.max() * 1.01 + 0.01, 60)
        dist.hist(values, bins=bins, weights=counts / counts.sum(), histtype="step", label=label)
        percentiles = np.array([0, 50, 75, 90, 95, 99, 99.5, 99.9, 99.95, 99.99])
        spectrum.plot(1.0 / (1.0 - percentiles / 100.0),
                      [hist.get_value_at_percentile(float(p)) / 1000.0 for p in percentiles], marker="o", label=label)
    dist.set_xscale("log")
    ticks = [t for t in (0.1, 0.2, 0.5, 1, 2, 3, 5, 10, 20, 30, 50, 100, 200, 500, 1000, 2000, 5000)
             if lowest / 2 <= t <= highest * 2]
    dist.xaxis.set_major_locator(FixedLocator(ticks))
    dist.set_xticks(ticks, [f"{t:g}" for t in ticks])
    dist.xaxis.set_minor_formatter(NullFormatter())
    dist.set_xlabel("latency, ms (scheduled send of the window's last frame -> forecast received)")
    dist.set_ylabel("fraction of forecasts")
    dist.set_title("distribution")
    spectrum.set_xscale("log")
    spectrum.set_xticks([1, 2, 10, 100, 1000, 10000], ["0%", "50%", "90%", "99%", "99.9%", "99.99%"])
    spectrum.xaxis.set_minor_formatter(NullFormatter())
    spectrum.set_xlabel("percentile")
    spectrum.set_ylabel("latency, ms")
    spectrum.set_title("percentile spectrum")
    for axis in (dist, spectrum):
        axis.grid(True, alpha=0.3)
        axis.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_json(data: dict, path: Path) -> None:
    """`data` with the run's provenance (CPU, date, commit, command) first, so the file alone says where
    its figures came from."""
    path.write_text(json.dumps({"provenance": provenance(), **data}, indent=2, default=float) + "\n")
