"""The live page's figures (docs/ui.md): `kneecast loadtest --page` and `kneecast loadtest --observer-cost N`.

--page plays the page in headless Chromium (kneecast.loadtest.headless_page) against a server subprocess
and reports what the page measured itself: send lag, frames behind, forecasts, latency, MAE.
--observer-cost runs one real-time session (the load generator) without and with N read-only
observers, in interleaved rounds, and compares its p99.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import httpx
import websockets

from kneecast.loadtest.load_generator import LoadConfig, run_load
from kneecast.loadtest.report import machine, write_json
from kneecast.loadtest.server_process import CpuMeter, ServerProcess
from kneecast.loadtest.stream_load import stream_frames


def page(seconds: float, horizons_ms: str, out_dir: Path, server_args: list[str]) -> dict:
    """One run of the page; its final screenshot goes to out_dir/ui.png."""
    from kneecast.loadtest.headless_page import play_page

    out_dir.mkdir(parents=True, exist_ok=True)
    with ServerProcess(extra_args=server_args, log_path=out_dir / "server.log") as server:
        meter = CpuMeter(server.pid)
        meter.start()
        snapshot, png, errors = asyncio.run(play_page(server.http_url, seconds=seconds, horizons_ms=horizons_ms))
        cpu = meter.stop()
    (out_dir / "ui.png").write_bytes(png)
    result = {"seconds": seconds, "server_args": server_args, "page": snapshot, "page_errors": errors, "server_cpu": cpu,
              "machine": machine()}
    write_json(result, out_dir / "page.json")
    return result


def page_markdown(result: dict) -> str:
    s = result["page"]
    lag, total, trip = s["sendLagMs"], s["serverTotalMs"], s["roundTripMs"]
    mae = ", ".join(f"{h:g} ms {m:.2f}" for h, m in zip(s["horizons_ms"], s["mae"]))
    return "\n".join([
        f"headless Chromium played {result['seconds']:g} s at 1 kHz; server flags: {' '.join(result['server_args']) or '(defaults)'}",
        f"- frames sent {s['received']} in {lag['n']} binary messages; most frames due but unsent at a tick: {s['maxBehindFrames']}; "
        f"largest socket backlog {s['maxBufferedBytes']} bytes",
        f"- send lag (sent - due, oldest frame of a message) p50 {lag['p50']:.2f} / p99 {lag['p99']:.2f} / max {lag['max']:.2f} ms",
        f"- forecasts {s['predictions']}, stale {s['stale']}; server total p50 {total['p50']:.2f} / p99 {total['p99']:.2f} ms; "
        f"page round trip p50 {trip['p50']:.2f} / p99 {trip['p99']:.2f} ms; server {result['server_cpu']['cores_used']} cores",
        f"- MAE deg: {mae}",
        *([f"- page errors: {result['page_errors'] or s['error']}"] if result["page_errors"] or s["error"] else []),
    ])  # fmt: skip


async def observe_until_closed(ws_url: str, session_id: str) -> int:
    """A read-only observer reading everything its session mirrors; returns the messages it got."""
    received = 0
    async with websockets.connect(f"{ws_url.rsplit('/v1/', 1)[0]}/v1/sessions/{session_id}/observe", max_queue=None) as ws:
        async for _ in ws:
            received += 1
    return received


async def observed_run(config: LoadConfig, frames, observers: int, http_url: str) -> tuple[dict, int]:
    """One load-generator session with `observers` observers attached as soon as it is listed."""
    load = asyncio.create_task(run_load(config, frames))
    mirrored = 0
    if observers:
        async with httpx.AsyncClient(base_url=http_url) as client:
            while not (listed := (await client.get("/v1/sessions")).json()["sessions"]):
                await asyncio.sleep(0.02)
        mirrored = sum(await asyncio.gather(*(observe_until_closed(config.url, listed[0]["id"]) for _ in range(observers))))
    return await load, mirrored


def observer_cost(observers: int, duration_s: float, rounds: int, out_dir: Path, server_args: list[str]) -> dict:
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    with ServerProcess(extra_args=["--max-observers", str(observers), *server_args], log_path=out_dir / "server.log") as server:
        config = LoadConfig(url=server.ws_url, sessions=1, duration_s=duration_s)
        frames = stream_frames(server.ws_url, None)
        for round_ in range(rounds):
            for n in (0, observers):  # interleaved, so a busy machine's drift hits both alike
                load, mirrored = asyncio.run(observed_run(config, frames, n, server.http_url))
                load.pop("_histogram")
                runs.append({"round": round_, "observers": n, "mirrored_messages": mirrored, "load": load})
    result = {"observers": observers, "duration_s": duration_s, "rounds": rounds, "server_args": server_args, "runs": runs,
              "machine": machine()}
    write_json(result, out_dir / "observer_cost.json")
    return result


def observer_markdown(result: dict) -> str:
    rows = ["| round | observers | forecasts | p50 ms | p99 ms | server p99 ms | stale | messages mirrored |", "|---|---|---|---|---|---|---|---|"]
    for run in result["runs"]:
        load = run["load"]
        rows.append(f"| {run['round']} | {run['observers']} | {load['forecasts']} | {load['latency_ms']['p50']:.2f} | "
                    f"{load['latency_ms']['p99']:.2f} | {load['server_reported_total_ms']['p99']:.2f} | {load['stale_replaced']} | "
                    f"{run['mirrored_messages']} |")  # fmt: skip
    mean = {n: [r["load"]["latency_ms"]["p99"] for r in result["runs"] if r["observers"] == n] for n in (0, result["observers"])}
    base, observed = (sum(v) / len(v) for v in mean.values())
    rows.append(f"\nmean p99 over rounds: {base:.2f} ms without, {observed:.2f} ms with {result['observers']} observers "
                f"({100 * (observed / base - 1):+.1f}%)")  # fmt: skip
    return "\n".join(rows)
