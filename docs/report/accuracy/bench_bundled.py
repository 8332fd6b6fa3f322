"""The bundled model's cost per window before and after it became focalgatednet-anchored, side by side.

`kneecast bench`'s own timing (loadtest/model_timing.py) of the onnxruntime variants of two bundled
artifacts in ONE process, round-robin, so both see the same machine load: the paper-faithful
`models/focalgatednet/1` from git (the last commit that shipped it) and the anchored one in models/.

    python docs/report/accuracy/bench_bundled.py [--runs 200] [--threads 2]
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

from kneecast.loadtest.model_timing import bundled_variants, results, sample_windows, time_batch_one, time_batches

PAPER_COMMIT = "9d3ee52"  # models/focalgatednet/1 = the paper-faithful focalgatednet


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        paper = Path(tmp) / "focalgatednet" / "1"
        paper.mkdir(parents=True)
        for name in ("manifest.json", "model.onnx", "model.int8.onnx"):
            blob = subprocess.run(["git", "show", f"{PAPER_COMMIT}:models/focalgatednet/1/{name}"], check=True,
                                  capture_output=True).stdout
            (paper / name).write_bytes(blob)
        variants = []
        for kind, folder in (("paper-faithful", paper), ("anchored", Path("models/focalgatednet/1"))):
            for v in bundled_variants(folder, args.threads, None):
                if v.runtime.startswith("onnxruntime"):
                    v.model = kind
                    variants.append(v)
        windows = sample_windows(64)
        time_batch_one(variants, windows, args.runs, warmup=20)
        time_batches(variants, windows, (8,), rounds=10)
        rows = {(r["model"], r["runtime"]): r for r in results(variants)}
    print("| runtime | paper-faithful p50 ms (batch 1) | anchored | ratio | paper-faithful ms/window (batch 8) | anchored | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for runtime in sorted({k[1] for k in rows}):
        a, b = rows[("paper-faithful", runtime)], rows[("anchored", runtime)]
        pa, pb = a["ms_per_window_by_batch"]["8"], b["ms_per_window_by_batch"]["8"]
        print(f"| {runtime} | {a['p50_ms']:.3f} | {b['p50_ms']:.3f} | {b['p50_ms'] / a['p50_ms']:.3f} | "
              f"{pa:.3f} | {pb:.3f} | {pb / pa:.3f} |")


if __name__ == "__main__":
    main()
