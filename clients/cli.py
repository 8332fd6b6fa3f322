"""`kneecast replay`: stream a recording to a running server, write forecasts.csv and forecasts.png.
`kneecast closed-loop`: what the forecast is worth to a lagging actuator (clients/closed_loop.py)."""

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

    c = subparsers.add_parser(
        "closed-loop", help="how much better a lagging actuator tracks the knee fed the forecast than the last angle",
        description="A joint behind a transport delay and a second-order position loop tracks the knee of each "
                    "recording, fed the last measured angle, constant-velocity extrapolation, or the newest forecast "
                    "that had arrived (at the horizon covering the lag and the forecast's own latency). Reports RMS "
                    "and peak tracking error and the residual lag per command. Offline without --url.")
    c.add_argument("recordings", nargs="+", metavar="RECORDING", help="recording files or 'synthetic', as replay takes")
    c.add_argument("--format", dest="fmt", help="the recordings' format (text and C3D files), e.g. biomechzoo")
    c.add_argument("--lag-ms", type=float, default=40.0, help="the actuator's transport delay (default 40)")
    c.add_argument("--bandwidth-hz", type=float, default=8.0, help="its position loop's natural frequency (default 8, an assumption)")
    c.add_argument("--damping", type=float, default=0.7, help="its position loop's damping ratio (default 0.7)")
    c.add_argument("--url", help="ws://host:port/v1/stream: stream in real time through this server (default: offline)")
    c.add_argument("--model", default="focalgatednet", help="the model (default focalgatednet)")
    c.add_argument("--models", type=Path, default=Path("models"), help="offline: the model repository (default models)")
    c.add_argument("--stride", type=int, default=10, help="frames between forecasts (default 10)")
    c.add_argument("--seconds", type=float, help="only the first SECONDS of each recording (synthetic: its length, default 30)")
    c.add_argument("--seed", type=int, default=0, help="synthetic: the generator seed (0: the bundled model's own person; another: a new one)")
    c.add_argument("--token", help="bearer token, when the server requires one")
    c.add_argument("--json", type=Path, help="write the report here")
    c.add_argument("--plot", type=Path, help="write the three joints against the knee here (PNG; matplotlib)")
    c.set_defaults(handler=run_closed_loop)


def run_closed_loop(args: argparse.Namespace) -> int:
    from kneecast.clients.closed_loop import Actuator, closed_loop, offline_forecaster, plot, served_forecasts, write_json
    from kneecast.clients.replay import load_recording
    from kneecast.clients.stream import KneecastError

    try:
        trials = [load_recording(r, fmt=args.fmt, seconds=args.seconds, seed=args.seed) for r in args.recordings]
        if args.url:
            from kneecast.clients.http import models

            served = {m["name"]: m for m in models(args.url, token=args.token)}
            if args.model not in served:
                raise ValueError(f"the server does not serve {args.model!r}; it serves {', '.join(served)}")
            channels = [c["name"] for c in served[args.model]["manifest"]["channels"]]
            forecasts_of = lambda trial: served_forecasts(args.url, trial, channels, args.stride, args.model, args.token)  # noqa: E731
        else:
            from kneecast.service.repository import ModelRepository

            forecasts_of = offline_forecaster(ModelRepository(args.models).resolve(args.model), args.stride)
        report = closed_loop(trials, Actuator(args.lag_ms, args.bandwidth_hz, args.damping), forecasts_of, args.stride)
    except (KneecastError, ValueError, FileNotFoundError, RuntimeError) as error:
        raise SystemExit(f"kneecast closed-loop: {error}") from error
    reach = f" (the model reaches {report['model_reach_ms']} ms: its last step is used)" if report["horizon_ms"] > report["model_reach_ms"] else ""
    print(f"actuator lag {report['lag_ms']:g} ms (+ {report['actuator']['group_delay_ms']} ms position loop), horizon "
          f"{report['horizon_ms']} ms{reach}, forecast latency p50 {report['forecast_latency_ms']['p50']} ms, {report['scored_s']} s scored")
    for name, r in report["commands"].items():
        print(f"  {name:18s} RMS {r['rms_deg']:6.2f} deg  peak {r['peak_deg']:6.2f} deg  residual lag {r['residual_lag_ms']:+5.0f} ms")
    print(f"kneecast lowers the RMS tracking error by {100 * report['rms_reduction_vs_hold']:.0f} % against holding the last angle")
    if args.json:
        write_json(args.json, report)
    if args.plot:
        plot(args.plot, report)
    return 0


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
