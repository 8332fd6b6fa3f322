"""`kneecast loadtest` (stream load: open-loop sessions, sweep, per-frame server CPU) and `kneecast
bench` (model timing: the 2.98 ms check, cost per window by batch size, zoo architectures)."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

# The pyproject extra each subcommand needs beyond the serving install (kneecast/cli.py hides a
# command whose extra is not installed).
EXTRAS = {"loadtest": "tools", "bench": "train"}


def register(subparsers) -> None:
    load = subparsers.add_parser(
        "loadtest", help="open-loop streaming load test against a server (or one it starts on 127.0.0.1)",
        description="N sessions stream frames on a fixed clock; each forecast is timed from the scheduled send "
                    "of the frame that completed its window. Writes loadtest.json/.md/.png (or sweep.*) to --out. "
                    "--frames-cost instead streams flat out to its own server and reports the server's CPU time "
                    "per 1000 frames, JSON and binary, with and without inference (frame_cost.json/.md).")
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
    load.add_argument("--levels", help="sweep: comma-separated session counts to try in order, e.g. 16,24,32,40,48 "
                                       "(default 1, 2, 4, ... up to --max-sessions)")
    load.add_argument("--retries", type=int, default=1, help="sweep: reruns of a failing level before it counts (default 1)")
    load.add_argument("--aligned", action="store_true",
                      help="all sessions send in the same instant (worst case; default: staggered over a message period)")
    load.add_argument("--frames-cost", action="store_true",
                      help="server CPU per 1000 frames of the per-frame path, streamed flat out (its own server only)")
    load.add_argument("--frames", type=int, default=200_000, help="--frames-cost: frames per run (default 200000)")
    load.add_argument("--page", action="store_true",
                      help="play the live page /ui/ in headless Chromium (`make system-packages`) for --duration s against its own "
                           "server: the page's own send lag, forecasts, latency and MAE (page.json, ui.png)")
    load.add_argument("--observer-cost", type=int, metavar="N",
                      help="one session's p99 without and with N read-only observers, --rounds interleaved (its own server)")
    load.add_argument("--rounds", type=int, default=3, help="--observer-cost: rounds of (0, N) observers (default 3)")
    load.add_argument("--chaos", action="store_true",
                      help="the healthy load as measured here, plus a hostile mix (--mix) for --duration s, after "
                           "--baseline-duration s of the healthy load alone (--cycles: alternating); server RSS, fds, "
                           "CPU and readiness sampled (chaos.*)")
    load.add_argument("--mix", help="--chaos: ACTOR=COUNT,... of slow_reader, disconnect, garbage, oversize, nan, "
                                    "session_flood, half_open (default: 2,2,1,1,1,1,4 of them)")
    load.add_argument("--baseline-duration", type=float, default=30.0,
                      help="--chaos: seconds of the healthy load alone first, for the p99 ratio (0: none; default 30)")
    load.add_argument("--cycles", type=int, default=1,
                      help="--chaos: alternate this many times between --baseline-duration/N s alone and --duration/N s "
                           "with the mix, so the p99 ratio compares neighbours on a machine whose speed drifts (default 1)")
    load.add_argument("--sample-interval", type=float, default=1.0, help="--chaos: seconds between server samples (default 1)")
    load.add_argument("--hostile-priority", default="idle", metavar="idle|N",
                      help="--chaos: how the mix's process is scheduled: idle (SCHED_IDLE: only CPU time no other thread "
                           "wants, as attackers on other machines take none from the server) or N, a nice increment 0-19 "
                           "(0: the server's priority; default idle)")
    load.add_argument("--newcomers", action="store_true",
                      help="--chaos: a legitimate session also connects a quarter into each mix phase; its delivery and "
                           "latency in its first 5 s (the server's probation) and after, reported apart (chaos.json "
                           "`newcomers`)")
    load.add_argument("--actor-cost", action="store_true",
                      help="--chaos: no healthy load; each actor of --mix alone for --duration s against a fresh server, "
                           "its server CPU (actor-cost.*)")
    load.add_argument("--replicas", type=int, metavar="N",
                      help="N `kneecast serve` replicas behind HAProxy (`make system-packages`); --kill-at s into the run one "
                           "replica is killed with SIGKILL and its clients reconnect (replicas.*)")
    load.add_argument("--kill-at", type=float, help="--replicas: seconds into the run to kill a replica (default: half of --duration)")
    load.set_defaults(handler=run_loadtest)

    bench = subparsers.add_parser(
        "bench", help="model timing: PyTorch eager vs onnxruntime fp32/int8, batch 1 and by batch size",
        description="Checks the paper's 2.98 ms inference claim on this CPU: the paper preset and the bundled "
                    "model at batch 1, and the cost per window at each --batches size (what batching can gain). "
                    "--arch adds zoo architectures. Writes bench.json and bench.md to --out.")
    bench.add_argument("--runs", type=int, default=None, help="timed batch-1 runs per variant after warm-up (default 1000)")
    bench.add_argument("--warmup", type=int, default=None, help="untimed runs first (default 20)")
    bench.add_argument("--batch-runs", type=int, default=None, help="interleaved rounds per batch size (default 20)")
    bench.add_argument("--batches", default="8", help="comma-separated batch sizes timed per window (default 8), "
                                                      "e.g. 1,2,4,8,16")
    bench.add_argument("--threads", type=int, default=2, help="intra-op threads for torch and onnxruntime (default 2)")
    bench.add_argument("--graph-level", choices=("disable", "basic", "extended", "all"),
                       help="onnxruntime graph optimisation (default: as kneecast serve, basic for fp32, all for int8)")
    bench.add_argument("--arch", help="also time these zoo architectures, comma-separated; 'attention' = the "
                                      "paper's ablations, Informer and Autoformer")
    bench.add_argument("--preset", default="compact", help="--arch: the size preset (default compact)")
    bench.add_argument("--quick", action="store_true",
                       help="fewer runs (200 batch-1 runs, 10 warm-up, 5 batch rounds) unless given: the whole table in a few minutes")
    bench.add_argument("--int8-sweep", action="store_true",
                       help="also time the static int8 options export/quantize.py chose between (unserved rows)")
    bench.add_argument("--models", default="models", help="model repository holding the bundled model")
    bench.add_argument("--out", type=Path, required=True, help="report folder")
    bench.set_defaults(handler=run_bench)


def run_loadtest(args: argparse.Namespace) -> int:
    from kneecast.loadtest.load_generator import LoadConfig
    from kneecast.loadtest.report import run_markdown, sweep_markdown
    from kneecast.loadtest.stream_load import loadtest, sweep

    server_args = shlex.split(args.server_args)
    if args.page or args.observer_cost:
        from kneecast.loadtest import page_load

        if args.url or args.sweep:
            raise SystemExit("kneecast loadtest: --page and --observer-cost start their own server; they take neither --url nor --sweep")
        if args.page:
            print(page_load.page_markdown(page_load.page(args.duration, args.horizons or "20,60,100", args.out, server_args)))
        else:
            print(page_load.observer_markdown(page_load.observer_cost(args.observer_cost, args.duration, args.rounds, args.out, server_args)))
        print(f"reports in {args.out}/")
        return 0
    if args.frames_cost:
        from kneecast.loadtest.frame_cost import frame_cost, markdown

        if args.url or args.sweep:
            raise SystemExit("kneecast loadtest: --frames-cost starts its own server (its CPU is the figure); "
                             "it takes neither --url nor --sweep")
        print(markdown(frame_cost(args.frames, args.chunk, args.out, server_args)))
        print(f"reports in {args.out}/")
        return 0
    horizons = tuple(float(h) for h in args.horizons.split(",")) if args.horizons else None
    config = LoadConfig(url=args.url or "", sessions=args.sessions, duration_s=args.duration, chunk=args.chunk,
                        rate_hz=args.rate, stride=args.stride, encoding=args.encoding, horizons_ms=horizons,
                        drain_s=args.drain, token=args.token, aligned=args.aligned)
    if args.url and not args.url.startswith(("ws://", "wss://")):
        raise SystemExit(f"--url must be a ws:// or wss:// URL of /v1/stream, got {args.url!r}")
    if args.levels and not args.sweep:
        raise SystemExit("kneecast loadtest: --levels is for --sweep")
    if args.chaos:
        from kneecast.loadtest.chaos import chaos, chaos_markdown, parse_hostile_priority, parse_mix

        try:
            mix, priority = parse_mix(args.mix), parse_hostile_priority(args.hostile_priority)
        except ValueError as error:
            raise SystemExit(f"kneecast loadtest: {error}") from None
        if args.actor_cost:
            from kneecast.loadtest.chaos import actor_costs

            if args.url:
                raise SystemExit("kneecast loadtest: --actor-cost starts a server per actor; it takes no --url")
            actor_costs(mix, args.duration, server_args, args.out)
            print((args.out / "actor-cost.md").read_text())
            return 0
        if args.cycles < 1 or args.baseline_duration < 0:
            raise SystemExit(f"kneecast loadtest: --cycles must be >= 1 and --baseline-duration >= 0, got {args.cycles}, {args.baseline_duration}")
        result = chaos(config, args.out, args.url, server_args, mix, args.baseline_duration, args.sample_interval, args.cycles,
                       hostile_priority=priority, with_newcomers=args.newcomers)
        print(chaos_markdown(result))
    elif args.replicas:
        from kneecast.loadtest.replicas import replicas, replicas_markdown

        if args.url:
            raise SystemExit("kneecast loadtest: --replicas starts its own replicas and balancer; it takes no --url")
        print(replicas_markdown(replicas(config, args.replicas, args.out, server_args, args.kill_at)))
    elif args.sweep:
        try:
            levels = [int(n) for n in args.levels.split(",")] if args.levels else None
        except ValueError:
            raise SystemExit(f"kneecast loadtest: --levels must be comma-separated integers, got {args.levels!r}") from None
        if levels is not None and min(levels) < 1:
            raise SystemExit(f"kneecast loadtest: --levels must be session counts >= 1, got {args.levels!r}")
        print(sweep_markdown(sweep(config, args.out, args.url, server_args, args.budget_ms, args.max_sessions, args.retries, levels)))
    else:
        print(run_markdown(loadtest(config, args.out, args.url, server_args)))
    print(f"reports in {args.out}/")
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from kneecast.loadtest.model_timing import bench, parse_archs

    try:
        batches = tuple(int(b) for b in args.batches.split(","))
    except ValueError:
        raise SystemExit(f"kneecast bench: --batches must be comma-separated integers, got {args.batches!r}") from None
    defaults = (200, 10, 5) if args.quick else (1000, 20, 20)
    runs, warmup, batch_runs = (default if given is None else given
                                for given, default in zip((args.runs, args.warmup, args.batch_runs), defaults))
    bench(runs=runs, warmup=warmup, batch_runs=batch_runs, threads=args.threads,
          models_root=Path(args.models), out_dir=args.out, batches=batches, archs=parse_archs(args.arch),
          preset=args.preset, graph_level=args.graph_level, int8_sweep=args.int8_sweep)
    return 0
