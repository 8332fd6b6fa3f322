"""The adaptation tables of docs/training.md, from the committed runs of measure.py
(docs/results/adaptation/*.json): `--write` refreshes the block, a test checks it is current.

    python docs/report/adaptation/tables.py --write
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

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


def table(name: str) -> str:
    report = load(f"{name}-test")
    p = report["provenance"]
    lines = [f"**{SETS[name]}** (base `{report['base']}`; one run: {p['cpu']}, {p['cores']} cores, {p['date'][:10]}, "
             f"[JSON](results/adaptation/{name}-test.json)):", "",
             "| wearer | adapted on | scored on | " + " | ".join(f"{h} ms base → adapted" for h in SHOWN) + " | least gain | adapt wall time |",
             "|---|---:|---:|" + "---:|" * len(SHOWN) + "---|---:|"]
    for run in report["runs"]:
        mae = run["mae_deg"]
        cells = [f"{mae['base'][h]:.3f} → {mae['adapted'][h]:.3f} ({run['change'][h]:+.0%})" for h in SHOWN]
        lines.append(f"| {run['wearer']} | {run['adapt_s']:.1f} s | {run['held_out_s']:.1f} s | " + " | ".join(cells)
                     + f" | {worst_horizon(run)} | {run['adapt_wall_s']:.0f} s |")
    met = [r for r in report["runs"] if r["change"]["60"] <= GOAL and r["change"]["100"] <= GOAL]
    never_worse = [r for r in report["runs"] if max(r["change"].values()) <= 0.0]
    lines += ["", f"{len(met)} of {len(report['runs'])} runs lower the MAE by at least 15 % at both 60 and 100 ms; "
                  f"{len(never_worse)} of {len(report['runs'])} are no worse at any horizon."]
    return "\n".join(lines)


def refreshed(text: str) -> str:
    body = "\n\n".join(table(name) for name in SETS if (RESULTS / f"{name}-test.json").exists()) + "\n"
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
