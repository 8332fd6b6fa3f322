"""The README's performance rows against the JSON each one links (docs/results/performance/): every figure
a row quotes is its JSON's, no number in a row is left without one, the run cell names the JSON's CPU,
cores, load and date, the command cell is the command the JSON says wrote it, and the JSON was measured
with the bundled model now shipped. A stale or unbacked figure fails here, not in a reader's hands."""

from __future__ import annotations

import datetime
import json
import re
import shlex

import pytest

from kneecast.provenance import checkout_models
from tests.common import REPO

README = REPO / "README.md"
LINK = re.compile(r"\]\((docs/results/performance/[\w.-]+\.json)\)")
NUMBER = re.compile(r"(?<![\w.-])\d+(?:\.\d+)?(?:e[-+]?\d+)?")  # "2-core" and "0.045" count; "batch-1", "bf16" do not
MAX_BYTES = 32 * 1024  # summaries, not raw logs


def bench_row(report: dict, model: str, runtime: str | None = None) -> dict:
    """The bench row of `model` (its label's start) and `runtime`; without `runtime`, its fastest served one."""
    rows = [r for r in report["results"] if r["model"].startswith(model) and (r["runtime"] == runtime if runtime else r["served"])]
    return min(rows, key=lambda r: r["p50_ms"])


def bundled_model(report: dict) -> list[str]:
    fp32 = bench_row(report, "bundled", "onnxruntime fp32")
    return [f"p50 {fp32['p50_ms']:.2f} ms, p99 {fp32['p99_ms']:.2f} ms (onnxruntime fp32"]


def paper_model(report: dict) -> list[str]:
    best, fp32 = bench_row(report, "paper preset"), bench_row(report, "paper preset", "onnxruntime fp32")
    floors = report["floor"]["ms"][best["model"]]
    precision = min(floors, key=floors.get)
    claim = report["paper_claim_ms"]
    return [f"{best['params'] / 1e6:.1f} M params", f"{best['gflop_per_window']:.1f} GFLOP",
            f"fastest served: {best['runtime']} p50 {best['p50_ms']:.1f} ms", f"onnxruntime fp32 {fp32['p50_ms']:.1f} ms",
            f"the paper's {claim:g} ms", f"{'below' if floors[precision] > claim else 'above'} the {floors[precision]:.1f} ms",
            f"in {report['floor']['kernels'][precision]}"]


def one_session(report: dict) -> list[str]:
    c, latency = report["config"], report["latency_ms"]
    delivered = report["forecasts"] / report["expected_forecasts"]
    return [f"{c['sessions']} session at {c['rate_hz'] / 1e3:g} kHz", f"every {c['stride'] / c['rate_hz'] * 1e3:g} ms",
            f"p50 {latency['p50']:.1f} ms, p99 {latency['p99']:.1f} ms, {delivered:.1%} delivered".replace("%", " %")]


def sessions_per_machine(sweep: dict) -> list[str]:
    held = [level for level in sweep["levels"] if level["holds"]]
    failed = [level for level in sweep["levels"] if not level["holds"]]
    figures = [f"{sweep['provenance']['cores']}-core", f"p99 <= {sweep['budget_ms']:g} ms",
               f">= {sweep['min_delivered']:.0%} delivered".replace("%", " %"), f"**{sweep['max_sessions_within_budget']}**"]
    if held:
        best = held[-1]
        figures.append(f"(p99 {best['latency_ms']['p99']:.1f} ms, {best['forecasts'] / best['expected_forecasts']:.1%})"
                       .replace("%", " %"))
    if failed:
        n = failed[0]["config"]["sessions"]
        figures.append(f"{n} session{'s' if n > 1 else ''} reach{'' if n > 1 else 'es'} p99 {failed[0]['latency_ms']['p99']:.1f} ms")
    return figures


def replicas(report: dict) -> list[str]:
    return [f"{report['replicas']} replicas", f"{report['survivors']['lost']} forecasts lost on the others",
            f"next forecast {report['moved_max_resume_s']:.3f} s after the kill"]


def lsl_bridge(report: dict) -> list[str]:
    return [f"{report['recording']} recording, {report['max_wait_ms']:g} ms wait for a late stream",
            f"adds p99 {report['bridge_latency_ms']['p99']:.1f} ms beyond the service's own",
            f"MAE within {report['accuracy']['max_mae_difference_deg']:.2g} deg of offline"]


def ros2_node(report: dict) -> list[str]:
    return [f"ROS 2 node, {report['recording']} recording",
            f"adds p99 {report['node_latency_ms']['p99']:.1f} ms beyond the service's own",
            f"{report['forecast_rate_hz']:.0f} of {report['stride_rate_hz']:.0f} forecasts a second",
            f"within {report['max_forecast_difference_deg']:.1g} deg of the WebSocket path"]


def deploy(report: dict) -> list[str]:
    runs = report["runs"]
    return [f"{report['sessions']} sessions at 1 kHz", f"{sum(runs['deploy']['errors'].values())} errors",
            f"{runs['deploy']['reconnects']} reconnects", f"p99 {report['goals']['p99_ratio_to_runs_around']:.2f} x the runs around it",
            f"{runs['deploy']['stale_replaced']} of {runs['deploy']['expected_forecasts']} windows stale"]


# A row (found by these words in its first cell) -> the figures its JSON says it must quote.
ROWS = {"bundled model": bundled_model, "paper-sized model": paper_model, "streaming": one_session,
        "sessions one": sessions_per_machine, "behind HAProxy": replicas, "LSL bridge": lsl_bridge,
        "ROS 2 node": ros2_node, "a deploy under load": deploy}


def performance_rows(text: str) -> list[list[str]]:
    """The cells of each row of the README's performance table (the first after its heading)."""
    lines = text.splitlines()
    start = lines.index("## Performance and accuracy")
    header = next(i for i in range(start, len(lines)) if lines[i].startswith("| figure | value |"))
    rows = []
    for line in lines[header + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip().strip("|").split(" | ")])
    assert rows and all(len(row) == 4 for row in rows), "the table is | figure | value | run | command |"
    return rows


def check_rows(text: str) -> list[str]:
    """Every disagreement between the README's performance rows and their JSONs, as messages."""
    problems = []
    command = None
    shipped = {name: sha for name, sha in checkout_models(REPO).items() if name.startswith("focalgatednet/")}
    for label, value, run, command_cell in performance_rows(text):
        command = command if command_cell == "the same run" else command_cell.strip("`")
        links = LINK.findall(run)
        quoted = f"{label} | {value}"
        if not links:  # a row no JSON backs quotes no figure
            if NUMBER.search(quoted):
                problems.append(f"{label!r}: no docs/results JSON linked, yet it quotes {NUMBER.findall(quoted)}")
            continue
        spec = [key for key in ROWS if key in label]
        if len(spec) != 1 or len(links) != 1:
            problems.append(f"{label!r}: {len(spec)} specs in ROWS match it and it links {len(links)} JSONs; want one each")
            continue
        path = REPO / links[0]
        if not path.is_file() or path.stat().st_size > MAX_BYTES:
            problems.append(f"{label!r}: {links[0]} is missing or over {MAX_BYTES} bytes")
            continue
        report = json.loads(path.read_text())
        p = report.get("provenance") or {}
        if not all(p.get(k) for k in ("cpu", "cores", "date", "commit", "command")):
            problems.append(f"{links[0]}: provenance lacks cpu, cores, date, commit or command: {p}")
            continue
        datetime.datetime.fromisoformat(p["date"])
        if not re.fullmatch(r"[0-9a-f]{40}(-dirty)?", p["commit"]):
            problems.append(f"{links[0]}: commit {p['commit']!r} is not a git commit")
        if shlex.split(p["command"]) != shlex.split(command):
            problems.append(f"{label!r}: the command cell says `{command}`, {links[0]} was written by `{p['command']}`")
        if {k: v for k, v in (p.get("models") or {}).items() if k in shipped} != shipped:
            problems.append(f"{links[0]}: measured with other model files than the bundled ones shipped now; rerun `{p['command']}`")
        for wanted in ("one run", p["cpu"], f"{p['cores']} cores", f"load average {p['load_average'][0]:.1f}", p["date"][:10]):
            if wanted not in run:
                problems.append(f"{label!r}: its run cell should say {wanted!r} (from {links[0]})")
        rest = quoted
        for figure in ROWS[spec[0]](report):
            if figure not in quoted:
                problems.append(f"{label!r}: {links[0]} says {figure!r}, the row does not")
            rest = rest.replace(figure, "")
        if NUMBER.search(rest):
            problems.append(f"{label!r}: {NUMBER.findall(rest)} quoted, but not from {links[0]}")
    return problems


def test_every_performance_row_quotes_its_committed_json():
    problems = check_rows(README.read_text())
    assert not problems, "README performance rows disagree with docs/results/performance/:\n" + "\n".join(problems)


@pytest.mark.parametrize("edit", [("p50 ", "p50 9"), ("one run", "one  run"), ("--duration 15", "--duration 16"),
                                  ("no committed JSON yet", "no committed JSON yet, 99.84 % delivered")])
def test_a_stale_figure_run_or_command_fails(edit):
    """The check bites: a figure, a run cell or a command changed in the README alone is caught, and so
    is a figure in a row that links no JSON."""
    text = README.read_text()
    start = text.index("| figure | value |")
    old, new = edit
    at = text.index(old, start)
    assert check_rows(text[:at] + new + text[at + len(old):])


def test_a_figure_measured_on_another_bundled_model_fails(monkeypatch):
    shipped = checkout_models(REPO)
    rebuilt = {name: {variant: "0" * 64 for variant in files} if name.startswith("focalgatednet/") else files
               for name, files in shipped.items()}
    monkeypatch.setitem(globals(), "checkout_models", lambda repository: rebuilt)
    assert any("other model files" in problem for problem in check_rows(README.read_text()))
