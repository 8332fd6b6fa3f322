"""`kneecast replay`: stream a recording to a running server, write forecasts.csv and forecasts.png."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="stream a recording (Camargo tree, UCI/generic file, or 'synthetic') to a server",
        description="Streams RECORDING to the server's /v1/stream, prints a line per second (frames sent, "
                    "forecasts, latency p50/p99), then writes forecasts.csv and forecasts.png (true knee angle "
                    "against the forecasts, each drawn at the time it predicts; needs matplotlib, the 'tools' extra) "
                    "to --out.")
    p.add_argument("recording", help="'synthetic', a Camargo-layout folder, or a recording file (UCI format "
                                     "recognised; others, C3D included, need --format)")
    p.add_argument("--url", default="ws://127.0.0.1:8000/v1/stream", help="server WebSocket URL")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--realtime", dest="realtime", action="store_true", default=True,
                      help="send at the recording's rate (default)")
    pace.add_argument("--fast", dest="realtime", action="store_false",
                      help="lock-step: send the next message as soon as the server answered the last one")
    p.add_argument("--out", type=Path, default=Path("reports/replay"), help="output folder (default reports/replay)")
    p.add_argument("--format", dest="fmt", help="the recording's format (a bundled name or a FORMAT.json): text and C3D files")
    p.add_argument("--trial", help="Camargo tree: the trial whose name contains this (default: the first)")
    p.add_argument("--seconds", type=float, help="replay only the first SECONDS (synthetic: its length, default 30)")
    p.add_argument("--fill-missing", choices=("zero",),
                   help="stream model channels the recording lacks as 0.0 (default: refuse, naming them)")
    p.add_argument("--stride", type=int, default=10, help="frames between forecasts (default 10)")
    p.add_argument("--chunk", type=int, help="frames per message (default: the stride)")
    p.add_argument("--horizons", help="comma-separated horizons in ms (default: the server's, 20,60,100)")
    p.add_argument("--encoding", choices=("binary", "json"), default="binary")
    p.add_argument("--token", help="bearer token, when the server requires one")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic trial")
    p.add_argument("--interval", type=float, default=0.9,
                   help="coverage of the band drawn around each forecast, when the model calibrated it (default 0.9; 0: none)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from kneecast.clients.replay import replay
    from kneecast.clients.stream import KneecastError

    horizons = [float(h) for h in args.horizons.split(",")] if args.horizons else None
    try:
        replay(args.recording, args.url, args.out, realtime=args.realtime, fmt=args.fmt, trial=args.trial,
               seconds=args.seconds, fill_missing=args.fill_missing, chunk=args.chunk, stride=args.stride,
               horizons_ms=horizons, encoding=args.encoding, token=args.token, seed=args.seed,
               interval=args.interval or None)
    except (KneecastError, ValueError, FileNotFoundError) as error:
        raise SystemExit(f"kneecast replay: {error}") from error
    return 0
