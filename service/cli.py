"""`kneecast serve` (the service) and `kneecast service-bench` (hot-path and latency figures).

Every Settings field is also a flag (`--max-batch 16` = `KNEECAST_MAX_BATCH=16`); a flag wins over
the environment, and both win over a model manifest's `serving` block. Heavy imports stay inside the handlers.
"""

from __future__ import annotations

import argparse
import sys


def add_settings_flags(parser: argparse.ArgumentParser) -> None:
    from .settings import SERVING_FIELDS, Settings

    for name, field in Settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        help_text = f"{field.description + '; ' if field.description else ''}env KNEECAST_{name.upper()}, default {field.default}"
        if name in SERVING_FIELDS:
            help_text += " (or the model manifest's `serving` block; a flag given wins over both)"
        if field.annotation is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS, help=help_text)
        elif isinstance(field.default, list):  # repeatable: --model a --model b:2
            parser.add_argument(flag, dest=name, action="append", default=argparse.SUPPRESS, metavar="NAME[:VERSION]", help=help_text)
        else:
            parser.add_argument(flag, dest=name, default=argparse.SUPPRESS, metavar=name.split("_")[-1].upper(), help=help_text)


def register(subparsers) -> None:
    serve = subparsers.add_parser("serve", help="serve the repository's models over WebSocket, /predict and KServe v2 (docs/PROTOCOL.md)")
    add_settings_flags(serve)
    serve.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info", "debug"])
    serve.set_defaults(handler=serve_command)

    bench = subparsers.add_parser("service-bench", help="measure the service: per-frame CPU cost, streaming latency")
    kinds = bench.add_subparsers(dest="kind", required=True)
    frames = kinds.add_parser("frames", help="CPU time of the per-frame path per 1000 frames, JSON and binary")
    frames.add_argument("--frames", type=int, default=200_000, help="frames per encoding")
    frames.add_argument("--frames-per-message", type=int, default=10)
    frames.set_defaults(handler=lambda args: _bench("frames_command", args))
    engine = kinds.add_parser("engine", help="onnxruntime time per window by batch size (what batching can gain)")
    engine.add_argument("--batches", default="1,2,4,8,16")
    engine.add_argument("--rounds", type=int, default=20)
    engine.add_argument("--threads", type=int, default=2)
    engine.add_argument("--variant", default="fp32", choices=["fp32", "int8"])
    engine.set_defaults(handler=lambda args: _bench("engine_command", args))
    latency = kinds.add_parser("latency", help="end-to-end latency of N real-time 1 kHz sessions against a server subprocess")
    latency.add_argument("--sessions", default="1,8", help="comma-separated session counts")
    latency.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    latency.add_argument("--stride", type=int, default=10)
    latency.add_argument("--encoding", choices=["json", "binary"], default="binary")
    latency.add_argument("--aligned", action="store_true", help="all sessions send at the same instant (default: staggered)")
    latency.add_argument("--server-args", default="", help="extra `kneecast serve` flags, e.g. '--max-batch 8'")
    latency.set_defaults(handler=lambda args: _bench("latency_command", args))
    observers = kinds.add_parser("observers", help="one real-time session's p99 without and with read-only observers")
    observers.add_argument("--observers", type=int, default=4, help="observers in the second configuration (also the server's cap)")
    observers.add_argument("--duration", type=float, default=10.0, help="seconds per run")
    observers.add_argument("--rounds", type=int, default=3, help="interleaved rounds of (0, N) observers")
    observers.add_argument("--stride", type=int, default=10)
    observers.add_argument("--server-args", default="", help="extra `kneecast serve` flags")
    observers.set_defaults(handler=lambda args: _bench("observers_command", args))
    ui = kinds.add_parser("ui", help="the live page in headless Chromium (`make chromium`): frames sent on schedule, its figures")
    ui.add_argument("--seconds", type=float, default=60.0, help="seconds of recording played")
    ui.add_argument("--horizons", default="20,60,100", help="horizons in ms, comma-separated")
    ui.add_argument("--screenshot", help="write the page's final screenshot here (PNG)")
    ui.add_argument("--server-args", default="", help="extra `kneecast serve` flags")
    ui.set_defaults(handler=lambda args: _bench("ui_command", args))


def settings_from_args(args: argparse.Namespace):
    """Settings from KNEECAST_* environment variables, overridden by the flags given on the command line."""
    from .settings import Settings

    return Settings(**{k: v for k, v in vars(args).items() if k in Settings.model_fields})


def serve_command(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from .repository import ModelArtifactError
    from .uvicorn_server import build_server

    try:
        settings = settings_from_args(args)
        server = build_server(settings, args.log_level)
    except ValidationError as error:
        print(f"kneecast serve: bad settings:\n{error}", file=sys.stderr)
        return 2
    except ModelArtifactError as error:
        print(f"kneecast serve: refusing to start, the model cannot be served: {error}", file=sys.stderr)
        return 2
    server.run()
    return 0 if server.started else 1


def _bench(name: str, args: argparse.Namespace) -> int:
    from . import bench

    return getattr(bench, name)(args)
