"""`kneecast ros2` (the node), `kneecast ros2-replay` (a recording on topics), `kneecast ros2-bench` (the loop, measured)."""

from __future__ import annotations

import argparse
from pathlib import Path

# The pyproject extra each subcommand needs (kneecast/cli.py hides a command whose extra is missing).
EXTRAS = {"ros2": "ros2", "ros2-replay": "ros2", "ros2-bench": "ros2"}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("ros2", help="bridge ROS 2 topics to a server; forecasts as sensor_msgs/JointState",
                              description="Subscribes to the topics MAPPING names (std_msgs/Float32MultiArray, sensor_msgs/Imu, "
                                          "sensor_msgs/JointState), aligns them online onto the model's clock, streams the "
                                          "frames to the server's /v1/stream and publishes each forecast as a JointState: one "
                                          "name per horizon, radians, header.stamp the last input frame's time (docs/ros2.md).")
    p.add_argument("mapping", type=Path, help="mapping file (JSON): topics, types, rates, fields, scales, knee signs")
    p.add_argument("--url", default="ws://127.0.0.1:8000/v1/stream", help="server WebSocket URL")
    p.add_argument("--stride", type=int, default=10, help="frames between forecasts (default 10)")
    p.add_argument("--horizons", help="comma-separated horizons in ms (default: the server's, 20,60,100)")
    p.add_argument("--node-name", default="kneecast", help="the ROS 2 node's name (default kneecast)")
    p.add_argument("--max-wait-ms", type=float, default=20.0, help="alignment lookahead: how long an on-time topic waits for a "
                   "late one before holding it (default 20, at least the slowest topic's period)")
    p.add_argument("--max-hold-ms", type=float, default=1000.0, help="a topic silent longer than this resets the alignment (default 1000)")
    p.add_argument("--topic-timeout", type=float, default=5.0, help="seconds before a topic that never published gets a notice (default 5)")
    p.add_argument("--seconds", type=float, help="stop after SECONDS (default: run until Ctrl+C)")
    p.add_argument("--token", help="bearer token, when the server requires one")
    p.set_defaults(handler=_node)

    r = subparsers.add_parser("ros2-replay", help="publish a recording on ROS 2 topics at its sensors' native rates, in real time",
                              description="Goniometers as one sensor_msgs/JointState topic (radians), IMUs as a sensor_msgs/Imu "
                                          "topic per location (m/s^2, rad/s), other groups (EMG) as std_msgs/Float32MultiArray; "
                                          "one message per sample. RECORDING as lsl-replay takes it: 'synthetic', a Camargo "
                                          "tree or file, a UCI/generic text file, a .c3d file.")
    r.add_argument("recording")
    r.add_argument("--write-mapping", type=Path, metavar="FILE", help="write the mapping `kneecast ros2` needs for these topics")
    r.add_argument("--model", help="the model the mapping names (default: the server's default)")
    r.add_argument("--prefix", default="/kneecast_replay", help="topic namespace (default /kneecast_replay)")
    r.add_argument("--seconds", type=float, help="publish only the first SECONDS (synthetic: its length, default 30)")
    r.add_argument("--wait-subscribers", type=float, default=10.0, metavar="S",
                   help="start once every topic has a subscriber, or after S seconds (default 10; 0: at once)")
    r.add_argument("--trial", help="Camargo tree: the trial whose name contains this (default: the first)")
    r.add_argument("--format", dest="fmt", help="the recording's format (a FORMAT.json or a bundled name): text and C3D files")
    r.add_argument("--seed", type=int, default=0, help="seed of the synthetic trial")
    r.set_defaults(handler=_replay)

    b = subparsers.add_parser("ros2-bench", help="ros2-replay -> ros2 node -> service -> a forecast subscriber on one machine; prints the goals",
                              description="Runs the loop: a server and ros2-replay in their own processes, the node and a "
                                          "subscriber to its forecasts here. Prints the forecasts' rate, their largest "
                                          "difference from the same recording streamed over the WebSocket, and the node's "
                                          "added latency (docs/ros2.md).")
    b.add_argument("--recording", default="synthetic", help="as ros2-replay's RECORDING (default synthetic)")
    b.add_argument("--format", dest="fmt", help="the recording's format, as ros2-replay's --format")
    b.add_argument("--model", help="served model (default: the repository's default)")
    b.add_argument("--models", type=Path, help="model repository (default: the bundled models/)")
    b.add_argument("--seconds", type=float, default=20.0, help="seconds of the recording to replay (default 20)")
    b.add_argument("--stride", type=int, default=10)
    b.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    b.set_defaults(handler=_bench)


def _node(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from kneecast.clients.bridge import MappingError
    from kneecast.clients.stream import KneecastError

    from .mapping import load_mapping
    from .node import RosBridge

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    horizons = [float(h) for h in args.horizons.split(",")] if args.horizons else None
    try:
        mapping = load_mapping(args.mapping)
        bridge = RosBridge(mapping, args.url, where=str(args.mapping), stride=args.stride, horizons_ms=horizons,
                           token=args.token, node_name=args.node_name, max_wait_ms=args.max_wait_ms,
                           max_hold_ms=args.max_hold_ms, topic_timeout_s=args.topic_timeout)  # fmt: skip
        stats = asyncio.run(bridge.run(duration_s=args.seconds))
    except (MappingError, KneecastError) as error:
        raise SystemExit(f"kneecast ros2: {error}") from error
    except KeyboardInterrupt:
        return 0
    print(f"frames sent {stats.frames_sent}, forecasts {stats.forecasts}, alignment events {len(stats.events)}, "
          f"notices {len(stats.notices)}")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from kneecast.clients.bridge import write_mapping

    from .replay import TopicPublisher, published_topics, replay_mapping

    try:
        name, topics = published_topics(args.recording, prefix=args.prefix, seconds=args.seconds, seed=args.seed,
                                        trial=args.trial, fmt=args.fmt)  # fmt: skip
    except (ValueError, FileNotFoundError) as error:
        raise SystemExit(f"kneecast ros2-replay: {error}") from error
    publisher = TopicPublisher(topics)
    for t in topics:
        print(f"topic {t.topic} {t.type} at {t.rate_hz:g} Hz, {len(t.channels)} channels")
    if args.write_mapping:
        write_mapping(args.write_mapping, replay_mapping(topics, args.model))
        print(f"wrote {args.write_mapping}", flush=True)
    if args.wait_subscribers and not publisher.wait_for_subscribers(args.wait_subscribers):
        print(f"not every topic has a subscriber after {args.wait_subscribers:g} s; publishing anyway", flush=True)
    t0_ns = publisher.start()
    print(f"publishing {name} ({publisher.duration_s:.1f} s) from ROS time {t0_ns} ns; Ctrl+C stops", flush=True)
    try:
        publisher.wait()
    except KeyboardInterrupt:
        pass
    publisher.stop()
    return 0


def _bench(args: argparse.Namespace) -> int:
    from .bench import REPO_MODELS, bench

    figures = bench(args.recording, seconds=args.seconds, model=args.model, stride=args.stride,
                    model_repository=args.models or REPO_MODELS, fmt=args.fmt)  # fmt: skip
    print(f"loop: {figures['recording']} ({figures['seconds']:.1f} s, topics {len(figures['topics'])}) -> ros2 node -> "
          f"{figures['model']} -> {figures['forecast_topic']}: {figures['frames_sent']} frames, "
          f"{figures['forecasts_received']} forecasts received ({figures['forecast_rate_hz']:.1f} Hz at stride "
          f"{figures['stride']}; {figures['windows_replaced_as_stale']} windows replaced as stale), alignment/server events {len(figures['events'])}, notices {len(figures['notices'])}")
    print(f"against the WebSocket path (the node's samples held offline onto the ticks, streamed as one session): largest forecast "
          f"difference {figures['max_forecast_difference_deg'] or 0:.2e} deg over {figures['compared_forecasts']} forecasts, "
          f"{figures['max_forecast_difference_clean_deg'] or 0:.2e} deg over the {figures['clean_forecasts']} clear of hold runs; "
          f"largest frame difference {figures['max_frame_difference']:.2e}")
    late = {t.rsplit("/", 2)[-2] if t.endswith("/imu") else t.rsplit("/", 1)[-1]: p for t, p in figures["placed_late_ms"].items()}
    print("samples placed after the replay's times (ms, min..max): " + ", ".join(f"{t} {p['min']:g}..{p['max']:g}" for t, p in late.items()))
    lat = figures["node_latency_ms"]
    print(f"node latency beyond the service's own: p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms; sensor time -> "
          f"forecast at the subscriber p50 {figures['end_to_end_ms']['p50']:.2f} ms, p99 {figures['end_to_end_ms']['p99']:.2f} ms")
    print("cores used: " + ", ".join(f"{name} {used:.2f}" for name, used in figures["cores_used"].items()))
    if args.json:
        from kneecast.loadtest.report import write_json

        write_json(figures, args.json)
    return 0
