"""`kneecast loadtest --frames-cost`: the server's CPU time per 1000 frames on the per-frame path.

One session streams pre-encoded frame messages flat out (no clock) to a server subprocess, JSON and
binary; the server's CPU comes from /proc, so the client's own work is not in the figure. Stride
10000 measures the frame path alone (almost no window completes); stride 10 adds windows, inference
and predictions (at this flat-out rate freshest-window-wins replaces most windows as stale).
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

from kneecast.clients.http import models
from kneecast.clients.stream import KneecastError, Prediction, StreamClient
from kneecast.loadtest.load_generator import FramePayloads, frame_data
from kneecast.loadtest.report import cpu_label, machine, write_json
from kneecast.loadtest.server_process import CpuMeter, ServerProcess

STRIDES = (10_000, 10)  # frame path only; frame path + windows + inference
ENCODINGS = ("json", "binary")
RECEIVE_TIMEOUT_S = 30.0  # a server that stops answering ends the run with an error, not a hang
DRAIN_S = 0.5  # quiet time after which no prediction is still in flight


async def stream_flat_out(url: str, payloads: FramePayloads, n_messages: int, stride: int) -> tuple[int, float]:
    """Send `n_messages` as fast as the socket takes them; returns (predictions received, seconds
    until the server had handled every message).

    A second `start` after the frames is answered with `already_started` once every message before
    it is handled; predictions still in flight then are waited for until none came for DRAIN_S, so
    that their inference is in the CPU figure too."""
    async with StreamClient(url) as client:
        await client.start(stride=stride, encoding=payloads.encoding)
        t0 = time.perf_counter()

        async def receive() -> tuple[int, float]:
            predictions, handled_s = 0, None
            while True:
                try:
                    message = await client.recv(timeout=DRAIN_S if handled_s is not None else RECEIVE_TIMEOUT_S)
                except asyncio.TimeoutError:
                    if handled_s is None:
                        raise
                    return predictions, handled_s
                except KneecastError as error:
                    if error.code != "already_started":
                        raise
                    handled_s = time.perf_counter() - t0
                    continue
                predictions += isinstance(message, Prediction)

        receiver = asyncio.create_task(receive())  # read while sending, so replies never back up
        for k in range(n_messages):
            await client.send_raw(payloads.message(k))
        await client.send_raw(json.dumps({"type": "start"}))
        return await receiver


def frame_cost(n_frames: int, chunk: int, out_dir: Path, server_args: list[str]) -> dict:
    """Server CPU per 1000 frames for every (stride, encoding); writes frame_cost.json and .md."""
    if n_frames < chunk or chunk < 1:
        raise SystemExit(f"kneecast loadtest --frames-cost: --frames ({n_frames}) must be >= --chunk ({chunk}) >= 1")
    out_dir.mkdir(parents=True, exist_ok=True)
    n_messages = n_frames // chunk
    rows = []
    with ServerProcess(extra_args=server_args, log_path=out_dir / "server.log") as server:
        frames = frame_data(len(models(server.http_url)[0]["manifest"]["channels"]))
        for stride in STRIDES:
            for encoding in ENCODINGS:
                payloads = FramePayloads(frames, chunk, encoding)
                meter = CpuMeter(server.pid)
                meter.start()
                predictions, handled_s = asyncio.run(stream_flat_out(server.ws_url, payloads, n_messages, stride))
                cpu = meter.stop()
                rows.append({"encoding": encoding, "stride": stride, "frames": n_messages * chunk,
                             "server_cpu_ms_per_1000_frames": 1e6 * cpu["cpu_seconds"] / (n_messages * chunk),
                             "frames_per_s": n_messages * chunk / handled_s, "predictions": predictions,
                             "server_cpu": cpu})
    result = {"chunk": chunk, "n_channels": frames.shape[1], "machine": machine(), "results": rows}
    write_json(result, out_dir / "frame_cost.json")
    (out_dir / "frame_cost.md").write_text(markdown(result))
    return result


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [f"Per-frame path: {result['n_channels']} channels, {result['chunk']} frames per message, streamed flat "
             f"out; server CPU from /proc. CPU: {cpu_label(m)}.", "",
             "| encoding | stride | frames | server CPU ms / 1000 frames | frames/s | predictions |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in result["results"]:
        lines.append(f"| {r['encoding']} | {r['stride']} | {r['frames']} | {r['server_cpu_ms_per_1000_frames']:.2f} | "
                     f"{r['frames_per_s']:.0f} | {r['predictions']} |")
    lines += ["", f"Stride {STRIDES[0]}: the frame path only; stride {STRIDES[1]}: with windows, inference and "
                  "predictions (freshest-window-wins replaces most windows at this rate)."]
    return "\n".join(lines) + "\n"
