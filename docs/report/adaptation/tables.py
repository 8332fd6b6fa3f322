"""The adaptation tables of docs/training.md, from the committed runs of measure.py
(docs/results/adaptation/*.json): `--write` refreshes the block, a test checks it is current.

    python docs/report/adaptation/tables.py --write
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from kneecast.training.evaluate import WORSE_TOLERANCE_DEG

ROOT = Path(__file__).resolve().parents[3]
RESULTS = ROOT / "docs" / "results" / "adaptation"
DOC = ROOT / "docs" / "training.md"
BLOCK = re.compile(r"(<!-- adaptation tables.py -->\n)(.*?)(<!-- end -->)", re.S)
SETS = {"synthetic": "synthetic people of another generator seed, level walking",
        "biomechzoo": "biomechZoo's 3 untouched test people"}
SHOWN = ("20", "60", "100")
GOAL = -0.15  # the issue's: at least 15 % lower MAE at 60 and 100 ms


def load(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())


def worst_horizon(run: dict) -> str:
    """The horizon where adaptation did least good (the largest change), with that change."""
    h = max(run["change"], key=run["change"].get)
    return f"{h} ms {run['change'][h]:+.1%}"


def written(run: dict) -> bool:
    """Whether `kneecast adapt` would write this version: an epoch beat the base on the stop part, and
    it is no worse than the base at any horizon past float noise (training/adapt.py's rule)."""
    mae = run["mae_deg"]
    return run["improved_on_stop"] and all(mae["adapted"][h] <= mae["base"][h] + WORSE_TOLERANCE_DEG for h in mae["base"])


def table(name: str) -> str:
    report = load(f"{name}-test")
    p = report["provenance"]
    lines = [f"**{SETS[name]}** (base `{report['base']}`; one run: {p['cpu']}, {p['cores']} cores, {p['date'][:10]}, "
             f"[JSON](results/adaptation/{name}-test.json)):", "",
             "| wearer | adapted on | scored on | " + " | ".join(f"{h} ms base → adapted" for h in SHOWN)
             + " | least gain | written | adapt wall time |",
             "|---|---:|---:|" + "---:|" * len(SHOWN) + "---|---|---:|"]
    for run in report["runs"]:
        mae = run["mae_deg"]
        cells = [f"{mae['base'][h]:.3f} → {mae['adapted'][h]:.3f} ({run['change'][h]:+.0%})" for h in SHOWN]
        lines.append(f"| {run['wearer']} | {run['adapt_s']:.1f} s | {run['held_out_s']:.1f} s | " + " | ".join(cells)
                     + f" | {worst_horizon(run)} | {'yes' if written(run) else 'no'} | {run['adapt_wall_s']:.0f} s |")
    met = [r for r in report["runs"] if r["change"]["60"] <= GOAL and r["change"]["100"] <= GOAL]
    lines += ["", f"{len(met)} of {len(report['runs'])} runs lower the MAE by at least 15 % at both 60 and 100 ms; "
                  f"{sum(map(written, report['runs']))} of {len(report['runs'])} are no worse than the base at any horizon "
                  f"(past {WORSE_TOLERANCE_DEG:g} deg), so `kneecast adapt` writes them; it refuses the others."]
    return "\n".join(lines)


def end_to_end() -> str:
    """The one `kneecast adapt` run timed from data to written version (its own stdout JSON)."""
    run = load("cli-run")
    p = run["provenance"]
    return (f"One `kneecast adapt` end to end (recording read, {run['seconds']['adapt']:g} s adapted, scored, version "
            f"exported with parity and int8, on a synthetic wearer): **{run['elapsed_s']:.0f} s** ({p['cpu']}, "
            f"{p['cores']} cores, {p['date'][:10]}, [JSON](results/adaptation/cli-run.json)).")


def refreshed(text: str) -> str:
    parts = [table(name) for name in SETS if (RESULTS / f"{name}-test.json").exists()]
    if (RESULTS / "cli-run.json").exists():
        parts.append(end_to_end())
    body = "\n\n".join(parts) + "\n"
    return BLOCK.sub(lambda m: m.group(1) + body + m.group(3), text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="rewrite the block in docs/training.md (default: print it)")
    args = p.parse_args()
    text = DOC.read_text()
    if args.write:
        DOC.write_text(refreshed(text))
    else:
        print(BLOCK.search(refreshed(text)).group(2))


if __name__ == "__main__":
    main()
