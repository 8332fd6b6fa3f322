"""Check issue 10's two goals on a compare.py summary: the served variant is never worse than a floor,
and it is the best zoo model or within 5% of the best beyond the seed spread. Prints a Markdown table.

    python docs/report/accuracy/goals.py docs/report/accuracy/biomechzoo-3200/summary.json \
        --variant focalgatednet-anchored-step1 [--extra other.json]

`--extra` adds single-seed rows from a `kneecast experiment` results.json (round one's other zoo models).
"""

from __future__ import annotations

import argparse
import json

FLOORS = ("persistence", "constant-velocity")
# A variant that IS a floor at some step (step1 at 1 ms: p + 1 * (v - p)) matches it only to float rounding.
TIE_DEG = 1e-6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("summary")
    p.add_argument("--variant", required=True, help="the model checked: the one served for this set")
    p.add_argument("--extra", help="a kneecast experiment results.json whose other models join the comparison")
    args = p.parse_args()
    variant = args.variant
    summary = json.load(open(args.summary))["summary"]
    rows = {a: {h: (v["mae"], max(v["mae_seed_std"], v["mae_fold_std"])) for h, v in s.items()} for a, s in summary.items()}
    if args.extra:
        for arch, result in json.load(open(args.extra))["models"].items():
            if arch not in rows:
                rows[arch] = {h: (m["mae"], 0.0) for h, m in result["metrics"]["at"].items()}
    horizons = list(rows[variant])
    print("| | " + " | ".join(f"{h} ms" for h in horizons) + " |")
    print("|---|" + "---:|" * len(horizons))
    floor_line, best_line = [], []
    for h in horizons:
        mine, spread = rows[variant][h]
        floor = min(rows[f][h][0] for f in FLOORS)
        others = {a: r[h] for a, r in rows.items() if a != variant and a not in FLOORS and h in r}
        best_arch = min(others, key=lambda a: others[a][0])
        best, best_spread = others[best_arch]
        floor_line.append(f"{mine:.3f} vs {floor:.3f} {'ok' if mine <= floor + TIE_DEG else 'WORSE'}")
        ok = mine <= best or mine <= 1.05 * best + spread + best_spread
        best_line.append(f"{best_arch} {best:.3f} {'ok' if ok else 'NOT MET'}")
    print("| never worse than a floor | " + " | ".join(floor_line) + " |")
    print("| best of the zoo (5% + spread) | " + " | ".join(best_line) + " |")


if __name__ == "__main__":
    main()
