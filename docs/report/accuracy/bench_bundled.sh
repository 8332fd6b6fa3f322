#!/bin/sh
# The bundled model's cost per window before and after it became focalgatednet-anchored: the paper-faithful
# artifact (from git, the last commit that shipped it) and the anchored one (models/), timed by
# `kneecast bench --runs 200` twice each, alternated so both see the same machine load. ~5 min idle.
#     docs/report/accuracy/bench_bundled.sh [OUT]      (default OUT: reports/bench-bundled)
set -e
PY=${PY:-.venv/bin}
OUT=${1:-reports/bench-bundled}
PAPER_COMMIT=9d3ee52  # models/focalgatednet/1 = the paper-faithful focalgatednet
mkdir -p "$OUT/paper-models/focalgatednet/1"
for f in manifest.json model.onnx model.int8.onnx; do
  git show "$PAPER_COMMIT:models/focalgatednet/1/$f" > "$OUT/paper-models/focalgatednet/1/$f"
done
for round in 1 2; do
  $PY/kneecast bench --runs 200 --models "$OUT/paper-models" --out "$OUT/paper-$round" > /dev/null
  $PY/kneecast bench --runs 200 --models models --out "$OUT/anchored-$round" > /dev/null
done
$PY/python - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
rows = {}
for kind in ("paper", "anchored"):
    for r in (1, 2):
        for row in json.load(open(f"{out}/{kind}-{r}/bench.json"))["results"]:
            if row["model"].startswith("bundled"):
                figures = (row["p50_ms"], row["ms_per_window_by_batch"]["8"])
                rows.setdefault((row["runtime"], kind), []).append(figures)
print("| runtime | paper-faithful p50 ms, batch 1 | anchored | ratio | paper-faithful ms/window, batch 8 | anchored | ratio |")
print("|---|---:|---:|---:|---:|---:|---:|")
for runtime in sorted({k[0] for k in rows}):
    cells = []
    for i in (0, 1):  # the better of the two rounds of each: the load only ever slows a round down
        p, a = min(f[i] for f in rows[(runtime, "paper")]), min(f[i] for f in rows[(runtime, "anchored")])
        cells += [f"{p:.3f}", f"{a:.3f}", f"{a / p:.3f}"]
    print(f"| {runtime} | " + " | ".join(cells) + " |")
PY
