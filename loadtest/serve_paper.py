"""Serve the paper preset for real: train briefly on CPU, export, serve, load-test with 1 and 2 sessions.

    python -m kneecast.loadtest.serve_paper --out reports/paper-serve [--variant int8] [--runtime openvino]

Each step is the `kneecast` command a person would type (printed before it runs): `kneecast train`
(the paper preset, a few hundred windows: the weights' values do not change the cost), `kneecast
export` into a model repository under --out (not models/: the paper preset's graphs are ~100 MB),
then `kneecast loadtest`, which starts `kneecast serve` on that repository, with 1 and 2 sessions at
1 kHz / stride 10. The load-test reports land in --out/loadtest-<n>/; the summary table in
--out/serve_paper.md. `--preset compact` and the size flags make the same chain small (the test).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

MODEL_NAME = "focalgatednet-paper"


def chain(out: Path, preset: str = "paper", variant: str = "int8", runtime: str = "onnxruntime", sessions=(1, 2),
          duration_s: float = 15.0, minutes: float = 0.5, train_windows: int = 256, eval_stride: int = 40,
          threads: int = 2) -> list[list[str]]:
    """The commands, in order (every path under `out`)."""
    checkpoint, folder = out / "checkpoint.pt", out / "models" / MODEL_NAME / "1"
    kneecast = [sys.executable, "-m", "kneecast.cli"]
    server_args = (f"--model-repository {out / 'models'} --variant {variant} --runtime {runtime} "
                   f"--inference-workers 1 --intra-op-threads {threads} --max-batch 2")
    commands = [
        [*kneecast, "train", "focalgatednet", "--preset", preset, "--out", str(checkpoint), "--subjects", "1",
         "--minutes", str(minutes), "--epochs", "1", "--max-train-windows", str(train_windows),
         "--max-val-windows", "64", "--eval-stride", str(eval_stride), "--device", "cpu", "--no-progress"],
        [*kneecast, "export", str(checkpoint), "--out", str(folder), "--name", MODEL_NAME],
    ]
    for n in sessions:
        commands.append([*kneecast, "loadtest", "--sessions", str(n), "--duration", str(duration_s),
                         "--out", str(out / f"loadtest-{n}"), "--server-args", server_args])
    return commands


def run(out: Path, **options) -> list[dict]:
    """Run the chain; returns each load test's headline figures."""
    from kneecast.loadtest.stream_load import delivered

    out.mkdir(parents=True, exist_ok=True)
    for command in chain(out, **options):
        print("$ kneecast", shlex.join(command[3:]), flush=True)  # command[:3]: this python -m kneecast.cli
        # torch on one thread for train/export: on a shared 2-core machine a team of two stalls at every
        # op for a descheduled thread (docs/performance.md); serve's onnxruntime sets its own threads.
        env = {**os.environ, "OMP_NUM_THREADS": "1"} if command[3] in ("train", "export") else None
        subprocess.run(command, check=True, env=env)
    rows = []
    for folder in sorted(out.glob("loadtest-*"), key=lambda p: int(p.name.split("-")[1])):
        report = json.loads((folder / "loadtest.json").read_text())
        rows.append({"sessions": report["config"]["sessions"], **{k: report["latency_ms"][k] for k in ("p50", "p99")},
                     "delivered": delivered(report), "errors": report["errors"]})
    lines = ["| sessions | p50 ms | p99 ms | delivered |", "|---:|---:|---:|---:|"]
    lines += [f"| {r['sessions']} | {r['p50']:.2f} | {r['p99']:.2f} | {100 * r['delivered']:.1f} % |" for r in rows]
    (out / "serve_paper.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kneecast.loadtest.serve_paper", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for the checkpoint, the repository and the reports")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--variant", choices=("fp32", "int8", "bf16"), default="int8")
    parser.add_argument("--runtime", choices=("onnxruntime", "openvino"), default="onnxruntime")
    parser.add_argument("--duration", type=float, default=15.0, help="seconds per load test (default 15)")
    parser.add_argument("--minutes", type=float, default=0.5, help="synthetic minutes per mode to train and test on")
    parser.add_argument("--train-windows", type=int, default=256, help="training windows (one epoch)")
    parser.add_argument("--eval-stride", type=int, default=40, help="frames between test windows (>= 256 needed for parity)")
    args = parser.parse_args(argv)
    run(args.out, preset=args.preset, variant=args.variant, runtime=args.runtime, duration_s=args.duration,
        minutes=args.minutes, train_windows=args.train_windows, eval_stride=args.eval_stride)
    return 0


if __name__ == "__main__":
    sys.exit(main())
