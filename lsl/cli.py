"""`kneecast lsl` (the bridge), `kneecast lsl-replay` (a recording as LSL outlets), `kneecast lsl-bench` (the loop, measured)."""

from __future__ import annotations

import argparse
from pathlib import Path

# The pyproject extra each subcommand needs (kneecast/cli.py hides a command whose extra is missing).
EXTRAS = {"lsl": "lsl", "lsl-replay": "lsl", "lsl-bench": "lsl"}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("lsl", help="bridge Lab Streaming Layer streams to a server; forecasts as a KneeForecast outlet",
                              description="Resolves the streams MAPPING names, aligns them online onto the model's clock "
                                          "(LSL timestamps + time_correction), streams the frames to the server's /v1/stream "
                                          "and publishes each forecast on an LSL outlet of type KneeForecast, one channel per "
                                          "horizon, timestamped with the LSL time of its last input frame (docs/lsl.md).")
    p.add_argument("mapping", type=Path, help="mapping file (JSON): streams, channel indices, scales, knee signs")
    p.add_argument("--url", default="ws://127.0.0.1:8000/v1/stream", help="server WebSocket URL")
    p.add_argument("--stride", type=int, default=10, help="frames between forecasts (default 10)")
    p.add_argument("--horizons", help="comma-separated horizons in ms (default: the server's, 20,60,100)")
    p.add_argument("--outlet", default="kneecast-forecast", help="name of the KneeForecast outlet")
    p.add_argument("--max-wait-ms", type=float, help="alignment lookahead (default: the slowest stream's period)")
    p.add_argument("--max-hold-ms", type=float, default=1000.0, help="a stream silent longer than this resets the alignment (default 1000)")
    p.add_argument("--seconds", type=float, help="stop after SECONDS (default: run until Ctrl+C)")
    p.add_argument("--token", help="bearer token, when the server requires one")
    p.set_defaults(handler=_bridge)

    r = subparsers.add_parser("lsl-replay", help="publish a recording as LSL outlets at its sensors' native rates, in real time",
                              description="One outlet per sensor group (EMG, goniometers, IMU), each at its native rate, each "
                                          "sample with its own timestamp. RECORDING: 'synthetic', a Camargo tree or file, a "
                                          "UCI/generic text file, a .c3d file, or an .xdf file (each stream as recorded).")
    r.add_argument("recording")
    r.add_argument("--write-mapping", type=Path, metavar="FILE", help="write the mapping `kneecast lsl` needs for these outlets")
    r.add_argument("--model", help="the model the mapping names (default: the server's default)")
    r.add_argument("--prefix", default="kneecast-replay", help="outlet name prefix (default kneecast-replay)")
    r.add_argument("--seconds", type=float, help="publish only the first SECONDS (synthetic: its length, default 30)")
    r.add_argument("--loop", action="store_true", help="start over at the end, until Ctrl+C")
    r.add_argument("--trial", help="Camargo tree: the trial whose name contains this (default: the first)")
    r.add_argument("--format", dest="fmt", help="the recording's format (a FORMAT.json or a bundled name): text and C3D files")
    r.add_argument("--seed", type=int, default=0, help="seed of the synthetic trial")
    r.set_defaults(handler=_replay)

    b = subparsers.add_parser("lsl-bench", help="replay -> bridge -> service -> forecast outlet on loopback; prints the goals",
                              description="Runs the whole loop in this process (its own server on 127.0.0.1) and prints the "
                                          "bridge's latency, the alignment error, the accuracy through the bridge against the "
                                          "offline evaluation, and a simulated 100 ppm drift (docs/lsl.md).")
    b.add_argument("--recording", default="synthetic", help="as lsl-replay's RECORDING (default synthetic)")
    b.add_argument("--format", dest="fmt", help="the recording's format, as lsl-replay's --format")
    b.add_argument("--model", help="served model (default: the repository's default)")
    b.add_argument("--models", type=Path, help="model repository (default: the bundled models/)")
    b.add_argument("--seconds", type=float, default=20.0, help="seconds of the recording to replay (default 20)")
    b.add_argument("--stride", type=int, default=10)
    b.add_argument("--max-wait-ms", type=float, help="the bridge's alignment lookahead (default: the slowest stream's period)")
    b.add_argument("--drift-minutes", type=float, default=10.0, help="length of the simulated drift run (default 10)")
    b.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    b.set_defaults(handler=_bench)


def _bridge(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from kneecast.clients.stream import KneecastError

    from .bridge import Bridge
    from kneecast.clients.bridge import MappingError

    from .mapping import load_mapping

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    horizons = [float(h) for h in args.horizons.split(",")] if args.horizons else None
    try:
        mapping = load_mapping(args.mapping)
        bridge = Bridge(mapping, args.url, where=str(args.mapping), stride=args.stride, horizons_ms=horizons, token=args.token,
                        outlet_name=args.outlet, max_wait_ms=args.max_wait_ms, max_hold_ms=args.max_hold_ms)  # fmt: skip
        stats = asyncio.run(bridge.run(duration_s=args.seconds))
    except (MappingError, KneecastError) as error:
        raise SystemExit(f"kneecast lsl: {error}") from error
    except KeyboardInterrupt:
        return 0
    print(f"frames sent {stats.frames_sent}, forecasts {stats.forecasts}, alignment events {len(stats.events)}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from kneecast.clients.bridge import write_mapping

    from .replay import Publisher, load_published

    try:
        recording = load_published(args.recording, prefix=args.prefix, seconds=args.seconds, seed=args.seed,
                                   trial=args.trial, fmt=args.fmt)  # fmt: skip
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"kneecast lsl-replay: {error}") from error
    if args.write_mapping:
        write_mapping(args.write_mapping, recording.mapping(args.model))
        print(f"wrote {args.write_mapping}")
    publisher = Publisher(recording, loop=args.loop)
    for s in recording.streams:
        print(f"outlet {s.name!r} type {s.type} at {s.rate_hz:g} Hz, {len(s.channels)} channels, source_id {s.source_id!r}")
    publisher.start()
    print(f"publishing {recording.name} ({recording.duration_s:.1f} s{', looped' if args.loop else ''}); Ctrl+C stops")
    try:
        publisher.wait()
    except KeyboardInterrupt:
        publisher.stop()
    return 0


def _bench(args: argparse.Namespace) -> int:
    from .bench import REPO_MODELS, bench

    figures = bench(args.recording, seconds=args.seconds, model=args.model, stride=args.stride,
                    model_repository=args.models or REPO_MODELS, drift_minutes=args.drift_minutes,
                    max_wait_ms=args.max_wait_ms, fmt=args.fmt)  # fmt: skip
    acc, lat, align, drift = figures["accuracy"], figures["bridge_latency_ms"], figures["alignment"], figures["drift"]
    print(f"loop: {figures['recording']} ({figures['trial']}, {figures['seconds']:.1f} s, streams {figures['streams']}) "
          f"-> bridge -> {figures['model']} -> KneeForecast outlet: {figures['frames_sent']} frames, "
          f"{figures['forecasts_read']} forecasts read back, alignment/server events {len(figures['events'])}")
    print(f"bridge latency beyond the service's own: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms "
          f"(service total p50 {figures['service_total_ms']['p50']:.2f} ms, p99 {figures['service_total_ms']['p99']:.2f} ms)")
    print(f"alignment (lookahead {figures['max_wait_ms']:g} ms): online vs offline interpolation, largest difference "
          f"{align['max_abs_outside_holds']:.2e} in a channel's units outside hold runs; {align['held_frames']} of "
          f"{align['frames']} frames in {align['hold_runs']} hold runs (streams later than the lookahead), largest "
          f"difference over all frames {align['max_abs']:.2e} ({align['worst_channel']})")
    print("accuracy: MAE per horizon through the bridge / offline: "
          + ", ".join(f"{h:g} ms {b:.4f} / {o:.4f} deg" for h, b, o in zip(acc["horizons_ms"], acc["mae_bridge_deg"], acc["mae_offline_deg"]))
          + f"; largest MAE difference {acc['max_mae_difference_deg']:.2e} deg, largest forecast difference "
          f"{acc['max_forecast_difference_deg']:.2e} deg")
    print(f"drift: {drift['minutes']:g} min with one clock {drift['drift_ppm']:g} ppm fast ({drift['apart_ms']:.0f} ms apart "
          f"at the end): {drift['events']} gap/reset events, {drift['frames']} of {drift['expected_frames']} frames, "
          f"contiguous {drift['contiguous']}")
    print(f"forecast timestamps are their frames' LSL times: {figures['forecast_timestamps_are_frame_times']}")
    if args.json:
        from kneecast.loadtest.report import write_json  # with the provenance every report carries

        write_json(figures, args.json)
    return 0
