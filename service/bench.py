"""Service figures: CPU cost of the per-frame path, and streaming latency at 1 kHz (README "Serving").

Both start `kneecast serve` as a subprocess on 127.0.0.1 and drive it with a real WebSocket client
from this process, so the server's CPU (read from /proc) is the server's alone.

    kneecast service-bench frames                    # server CPU per 1000 frames, JSON and binary
    kneecast service-bench latency --sessions 1,8    # end-to-end p50/p99 of real-time sessions
    kneecast service-bench observers --observers 4   # what read-only observers cost their session's p99
    kneecast service-bench ui --seconds 60           # the live page in headless Chromium: frames sent on schedule?

The full open-loop load test with HDR histograms is `kneecast loadtest` (loadtest/).
"""

from __future__ import annotations

import asyncio
import json
import os
import shlex
import struct
import subprocess
import sys
import time
import urllib.request
from contextlib import contextmanager

import numpy as np

from .background import free_port


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, all threads, from /proc (Linux)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextmanager
def server_process(extra_args: str = ""):
    port = free_port()
    command = [sys.executable, "-m", "kneecast", "serve", "--port", str(port), "--log-level", "warning", *shlex.split(extra_args)]
    process = subprocess.Popen(command)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if process.poll() is not None:
                raise SystemExit(f"server exited with {process.returncode}")
            try:
                if urllib.request.urlopen(f"{url}/v2/health/ready", timeout=1).status == 200:
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        model = json.loads(urllib.request.urlopen(f"{url}/v1/models", timeout=5).read())["models"][0]
        yield process, f"ws://127.0.0.1:{port}/v1/stream", model
    finally:
        process.terminate()
        process.wait(timeout=30)


def engine_command(args) -> int:
    """onnxruntime time per window by batch size, rounds interleaved so a noisy machine hits all sizes alike."""
    from .engine import load_model
    from .settings import Settings

    settings = Settings(variant=args.variant, intra_op_threads=args.threads)
    model = load_model(settings, "focalgatednet")
    sizes = [int(v) for v in args.batches.split(",")]
    rng = np.random.default_rng(0)
    inputs = {b: rng.standard_normal((b, model.seq_len, model.n_channels)).astype(np.float32) for b in sizes}
    for b in sizes:  # warm-up
        for _ in range(5):
            model.run(inputs[b])
    per_window = {b: [] for b in sizes}
    for _ in range(args.rounds):
        for b in sizes:
            runs = max(1, max(sizes) // b)  # the same number of windows per size and round
            start = time.perf_counter()
            for _ in range(runs):
                model.run(inputs[b])
            per_window[b].append((time.perf_counter() - start) / (runs * b))
    print(f"{model.name} v{model.version} {model.variant}, {args.threads} intra-op threads, {args.rounds} interleaved rounds")
    print(f"{'batch':>5} {'ms / batch':>10} {'ms / window':>11} {'windows/s':>9}")
    for b in sizes:
        median = float(np.median(per_window[b]))
        print(f"{b:>5} {median * b * 1e3:>10.2f} {median * 1e3:>11.2f} {1 / median:>9.0f}")
    return 0


def synthetic_frames(n_frames: int, n_channels: int) -> np.ndarray:
    from kneecast.gait.synth import generate_trials  # numpy only; a realistic signal for the JSON number lengths

    data = generate_trials(subjects=1, minutes=0.1, seed=0, modes=("levelground",))[0].data
    reps = -(-n_frames // len(data))
    return np.ascontiguousarray(np.tile(data, (reps, 1))[:n_frames, :n_channels])


def encode(seq: int, frames: np.ndarray, encoding: str):
    if encoding == "binary":
        return struct.pack("<QI", seq, len(frames)) + frames.astype("<f4").tobytes()
    return json.dumps({"type": "frames", "seq": seq, "data": frames.tolist()})


async def stream_flat_out(url: str, data: np.ndarray, encoding: str, chunk: int, stride: int) -> tuple[int, int]:
    """Send everything as fast as possible; returns (messages, predictions) once the server processed all."""
    import websockets

    predictions = 0
    async with websockets.connect(url, max_queue=None) as ws:
        await ws.send(json.dumps({"type": "start", "encoding": encoding, "stride": stride}))
        ready = json.loads(await ws.recv())
        assert ready["type"] == "ready", ready
        messages = [encode(seq, data[seq : seq + chunk], encoding) for seq in range(0, len(data), chunk)]
        for message in messages:
            await ws.send(message)
        await ws.send(json.dumps({"type": "start"}))  # answered with already_started after every frame message
        while True:
            reply = json.loads(await ws.recv())
            predictions += reply["type"] == "prediction"
            if reply.get("code") == "already_started":
                return len(messages), predictions


def frames_command(args) -> int:
    with server_process() as (process, url, model):
        n_channels = len(model["manifest"]["channels"])
        data = synthetic_frames(args.frames, n_channels)
        print(f"per-frame path: {args.frames} frames of {n_channels} channels, {args.frames_per_message} frames/message, server CPU from /proc")
        print(f"{'encoding':<8} {'stride':>6} {'server CPU ms / 1000 frames':>28} {'frames/s':>10} {'predictions':>11}")
        for stride in (10_000, 10):
            for encoding in ("json", "binary"):
                before, start = cpu_seconds(process.pid), time.perf_counter()
                _, predictions = asyncio.run(stream_flat_out(url, data, encoding, args.frames_per_message, stride))
                cpu, wall = cpu_seconds(process.pid) - before, time.perf_counter() - start
                print(f"{encoding:<8} {stride:>6} {1000 * cpu / args.frames * 1000:>28.2f} {args.frames / wall:>10.0f} {predictions:>11}")
        print("stride 10000 = frame path only (no inference); stride 10 adds windows, inference and predictions "
              "(freshest-window-wins drops most windows at this flat-out rate)")  # fmt: skip
    return 0


def realtime_messages(data: np.ndarray, duration_s: float, stride: int, encoding: str) -> list:
    """A session's messages, encoded up front so the client's own encoding cannot make it late."""
    return [encode(k * stride, data[(k * stride) % (len(data) - stride) :][:stride], encoding) for k in range(int(duration_s * 1000 / stride))]


async def realtime_session(url: str, messages: list, stride: int, encoding: str, t0: float, offset_s: float, on_ready=None):
    """One 1 kHz session: a message of `stride` frames every stride ms on a fixed schedule (open loop).
    `on_ready(ready)`, when given, is awaited before the first message (which is due at t0 all the same)."""
    import websockets

    sent: dict[int, float] = {}  # message number -> scheduled send time
    latencies, server_total, stale = [], [], 0
    async with websockets.connect(url) as ws:
        await ws.send(json.dumps({"type": "start", "encoding": encoding, "stride": stride}))
        ready = json.loads(await ws.recv())
        assert ready["type"] == "ready", ready
        if on_ready is not None:
            await on_ready(ready)

        async def receive():
            nonlocal stale
            async for text in ws:
                reply = json.loads(text)
                if reply["type"] == "prediction":
                    latencies.append(time.perf_counter() - sent[reply["seq"] // stride])  # the message holding the window's last frame
                    server_total.append(reply["latency_ms"]["total"] / 1e3)
                    stale += reply["stale_replaced"]

        receiver = asyncio.create_task(receive())
        for k, message in enumerate(messages):
            due = t0 + offset_s + k * stride / 1000
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            sent[k] = due  # latency from the scheduled send time (no coordinated omission)
            await ws.send(message)
        await asyncio.sleep(0.2)
        receiver.cancel()
    return latencies, server_total, stale


def latency_command(args) -> int:
    print(f"1 kHz sessions, stride {args.stride} ({args.stride} frames per message), {args.encoding}, {args.duration:g} s each; "
          f"server flags: {args.server_args or '(defaults)'}")  # fmt: skip
    print(f"{'sessions':>8} {'forecasts':>9} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} {'server p50':>10} {'server p99':>10} {'stale':>5} {'server CPU %':>12}")
    with server_process(args.server_args) as (process, url, model):
        data = synthetic_frames(60_000, len(model["manifest"]["channels"]))
        for n in [int(v) for v in args.sessions.split(",")]:

            messages = [realtime_messages(data, args.duration, args.stride, args.encoding) for _ in range(n)]

            async def run():
                t0 = time.perf_counter() + 0.5
                jobs = [realtime_session(url, messages[i], args.stride, args.encoding, t0, 0 if args.aligned else i * args.stride / 1000 / n)
                        for i in range(n)]  # fmt: skip
                return await asyncio.gather(*jobs)

            before, start = cpu_seconds(process.pid), time.perf_counter()
            results = asyncio.run(run())
            cpu = (cpu_seconds(process.pid) - before) / (time.perf_counter() - start) * 100
            latencies = np.concatenate([r[0] for r in results]) * 1e3
            server = np.concatenate([r[1] for r in results]) * 1e3
            stale = sum(r[2] for r in results)
            p = lambda x, q: float(np.percentile(x, q))  # noqa: E731
            print(f"{n:>8} {len(latencies):>9} {p(latencies, 50):>7.2f} {p(latencies, 99):>7.2f} {latencies.max():>7.2f} "
                  f"{p(server, 50):>10.2f} {p(server, 99):>10.2f} {stale:>5} {cpu:>12.0f}")  # fmt: skip
    return 0


async def observe_until_closed(url: str, session_id: str) -> int:
    """A read-only observer reading everything its session mirrors; returns the messages it got."""
    import websockets

    received = 0
    async with websockets.connect(f"{url.rsplit('/v1/', 1)[0]}/v1/sessions/{session_id}/observe", max_queue=None) as ws:
        async for _ in ws:
            received += 1
    return received


def observers_command(args) -> int:
    """One real-time session's p99 without and with `--observers` observers, in interleaved rounds."""
    print(f"one 1 kHz session, stride {args.stride}, binary, {args.duration:g} s per run, {args.rounds} rounds of "
          f"(0, {args.observers}) observers interleaved; server flags: {args.server_args or '(defaults)'}")  # fmt: skip
    results = {0: ([], []), args.observers: ([], [])}
    mirrored = 0
    with server_process(f"--max-observers {args.observers} {args.server_args}") as (process, url, model):
        data = synthetic_frames(60_000, len(model["manifest"]["channels"]))
        messages = realtime_messages(data, args.duration, args.stride, "binary")

        async def run(observers: int):
            tasks = []

            async def attach(ready):
                tasks.extend(asyncio.create_task(observe_until_closed(url, ready["session"])) for _ in range(observers))
                await asyncio.sleep(0.3)  # connected before the first frames

            latencies, server_total, _ = await realtime_session(url, messages, args.stride, "binary", time.perf_counter() + 1.0, 0, attach)
            return latencies, server_total, sum(await asyncio.gather(*tasks))

        for _ in range(args.rounds):
            for observers in results:
                latencies, server_total, got = asyncio.run(run(observers))
                results[observers][0].extend(latencies)
                results[observers][1].extend(server_total)
                mirrored += got
    print(f"{'observers':>9} {'forecasts':>9} {'p50 ms':>7} {'p99 ms':>7} {'server p50':>10} {'server p99':>10}")
    p99 = {}
    for observers, (latencies, server_total) in results.items():
        latencies, server_total = np.array(latencies) * 1e3, np.array(server_total) * 1e3
        p99[observers] = (np.percentile(latencies, 99), np.percentile(server_total, 99))
        print(f"{observers:>9} {len(latencies):>9} {np.percentile(latencies, 50):>7.2f} {p99[observers][0]:>7.2f} "
              f"{np.percentile(server_total, 50):>10.2f} {p99[observers][1]:>10.2f}")  # fmt: skip
    (client_0, server_0), (client_n, server_n) = p99[0], p99[args.observers]
    print(f"with {args.observers} observers: client p99 {100 * (client_n / client_0 - 1):+.1f}%, server p99 "
          f"{100 * (server_n / server_0 - 1):+.1f}%; observers received {mirrored} messages")  # fmt: skip
    return 0


def ui_command(args) -> int:
    """The live page in headless Chromium, played against a server subprocess: the page's own figures."""
    from pathlib import Path

    from .ui_check import play_page

    with server_process(args.server_args) as (process, url, model):
        base_url = "http" + url.removeprefix("ws").rsplit("/v1/", 1)[0]
        before, start = cpu_seconds(process.pid), time.perf_counter()
        snapshot, png, errors = asyncio.run(play_page(base_url, seconds=args.seconds, horizons_ms=args.horizons))
        cpu = (cpu_seconds(process.pid) - before) / (time.perf_counter() - start) * 100
    if args.screenshot:
        Path(args.screenshot).write_bytes(png)
    lag, total, round_trip = snapshot["sendLagMs"], snapshot["serverTotalMs"], snapshot["roundTripMs"]
    print(f"headless Chromium played {args.seconds:g} s of a synthetic recording at 1 kHz (stride 10 = 100 Hz forecasts); "
          f"server flags: {args.server_args or '(defaults)'}")  # fmt: skip
    print(f"frames sent {snapshot['received']}, binary messages {lag['n']}, most frames due but unsent at a tick {snapshot['maxBehindFrames']}, "
          f"largest socket backlog {snapshot['maxBufferedBytes']} bytes")  # fmt: skip
    print(f"send lag (oldest frame of a message: sent - due) p50 {lag['p50']:.2f} ms, p99 {lag['p99']:.2f} ms, max {lag['max']:.2f} ms")
    print(f"forecasts {snapshot['predictions']}, stale {snapshot['stale']}; server total p50 {total['p50']:.2f} / p99 {total['p99']:.2f} ms; "
          f"page round trip p50 {round_trip['p50']:.2f} / p99 {round_trip['p99']:.2f} ms; server CPU {cpu:.0f}%")  # fmt: skip
    print("MAE deg: " + ", ".join(f"{h:g} ms {m:.2f}" for h, m in zip(snapshot["horizons_ms"], snapshot["mae"])))
    if errors or snapshot["error"]:
        print(f"page errors: {errors or snapshot['error']}")
        return 1
    return 0
