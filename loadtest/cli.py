"""`kneecast loadtest` (open-loop streaming load, sweep mode) and `kneecast bench` (the 2.98 ms check)."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path


def register(subparsers) -> None:
    load = subparsers.add_parser(
        "loadtest", help="open-loop streaming load test against a server (or one it starts on 127.0.0.1)",
        description="N sessions stream frames on a fixed clock; each forecast is timed from the scheduled send "
                    "of the frame that completed its window. Writes loadtest.json/.md/.png (or sweep.*) to --out.")
    load.add_argument("--sessions", type=int, default=1, help="concurrent sessions (default 1)")
    load.add_argument("--duration", type=float, default=10.0, help="seconds of sending per run (default 10)")
    load.add_argument("--out", type=Path, required=True, help="report folder")
    load.add_argument("--url", help="ws://host:port/v1/stream of a running server; default: start one on 127.0.0.1")
    load.add_argument("--server-args", default="", help="extra arguments for the `kneecast serve` it starts, quoted")
    load.add_argument("--chunk", type=int, default=10, help="frames per message (default 10)")
    load.add_argument("--rate", type=float, default=1000.0, help="frames per second per session (default 1000)")
    load.add_argument("--stride", type=int, default=10, help="frames between forecasts (default 10)")
    load.add_argument("--encoding", choices=("binary", "json"), default="binary")
    load.add_argument("--horizons", help="comma-separated horizons in ms (default: the server's)")
    load.add_argument("--drain", type=float, default=2.0, help="seconds to wait for forecasts after sending ends")
    load.add_argument("--token", help="bearer token, when the server requires one")
    load.add_argument("--sweep", action="store_true", help="sessions 1, 2, 4, ... until p99 exceeds --budget-ms")
    load.add_argument("--budget-ms", type=float, default=10.0, help="sweep p99 budget in ms (default 10)")
    load.add_argument("--max-sessions", type=int, default=64, help="sweep upper bound (default 64)")
    load.add_argument("--retries", type=int, default=1, help="sweep: reruns of a failing level before it counts (default 1)")
    load.set_defaults(handler=run_loadtest)

    bench = subparsers.add_parser(
        "bench", help="batch-1 inference timing: PyTorch eager vs onnxruntime fp32/int8, paper preset and bundled model",
        description="Checks the paper's 2.98 ms inference claim on this CPU. Writes bench.json and bench.md to --out.")
    bench.add_argument("--runs", type=int, default=1000, help="timed batch-1 runs per variant after warm-up (default 1000)")
    bench.add_argument("--warmup", type=int, default=20, help="untimed runs first (default 20)")
    bench.add_argument("--batch-runs", type=int, default=20, help="timed batch-8 runs per variant (default 20)")
    bench.add_argument("--threads", type=int, default=2, help="intra-op threads for torch and onnxruntime (default 2)")
    bench.add_argument("--models", default="models", help="model repository holding the bundled model")
    bench.add_argument("--out", type=Path, required=True, help="report folder")
    bench.set_defaults(handler=run_bench)


def run_loadtest(args: argparse.Namespace) -> int:
    from kneecast.loadtest.loadtest import loadtest, sweep
    from kneecast.loadtest.report import run_markdown, sweep_markdown
    from kneecast.loadtest.run import LoadConfig

    horizons = tuple(float(h) for h in args.horizons.split(",")) if args.horizons else None
    config = LoadConfig(url=args.url or "", sessions=args.sessions, duration_s=args.duration, chunk=args.chunk,
                        rate_hz=args.rate, stride=args.stride, encoding=args.encoding, horizons_ms=horizons,
                        drain_s=args.drain, token=args.token)
    server_args = shlex.split(args.server_args)
    if args.url and not args.url.startswith(("ws://", "wss://")):
        raise SystemExit(f"--url must be a ws:// or wss:// URL of /v1/stream, got {args.url!r}")
    if args.sweep:
        print(sweep_markdown(sweep(config, args.out, args.url, server_args, args.budget_ms, args.max_sessions, args.retries)))
    else:
        print(run_markdown(loadtest(config, args.out, args.url, server_args)))
    print(f"reports in {args.out}/")
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from kneecast.loadtest.bench import bench

    bench(runs=args.runs, warmup=args.warmup, batch_runs=args.batch_runs, threads=args.threads,
          models_root=Path(args.models), out_dir=args.out)
    return 0
