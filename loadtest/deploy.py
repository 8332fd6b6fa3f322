"""Does a streaming session notice a deploy? (docs/serving.md "Changing models while serving")

    python -m kneecast.loadtest.deploy --sessions 4 --seconds 20 --out docs/results/performance/deploy.json

One server (`kneecast serve --model-control explicit`) on a scratch repository: version 1 of the
bundled model served, a version 2 of the same files, and a version 3 whose manifest says 1 (it fails
verification). Sessions stream at 1 kHz, 10 frames a message, a forecast every 10 frames, each a
`ReconnectingStream` that pins no version, as a controller would. Three runs of the same length, one
after the other on the same server: `before` (no deploy), `deploy` (load version 2 at 30 % of the run,
a failed load of version 3 at 50 %, unload version 1 at 70 %: its sessions get `model_unloaded` and
reconnect to version 2), and `after` (no deploy, on version 2). Per run: the forecasts received
against the windows sent, the errors raised to the sessions, the reconnects, the version each session
ended on, and the latency from the scheduled send of the message completing a window to its forecast
(p50, p99). The goal: no forecast lost beyond those the runs around it lost (a window the server
replaced as stale), no error, and the deploy run's p99 within 1.5 x the mean of the runs around it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np

from kneecast.clients.stream import KneecastError, Prediction, Reconnected, ReconnectingStream
from kneecast.loadtest.load_generator import frame_data
from kneecast.loadtest.report import write_json
from kneecast.loadtest.server_process import REPO_ROOT, ServerProcess
from kneecast.provenance import record_command

CHUNK, STRIDE, RATE_HZ = 10, 10, 1000.0
ACTIONS = ((0.3, "load", 2), (0.5, "load", 3), (0.7, "unload", 1))  # (fraction of the run, route, version)


def scratch_repository(root: Path, model: str) -> Path:
    """`model` 1 as shipped, 2 the same files saying 2, 3 the same files still saying 1."""
    source = REPO_ROOT / "models" / model / "1"
    for version, says in ((1, 1), (2, 2), (3, 1)):
        folder = root / model / str(version)
        shutil.copytree(source, folder)
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["version"] = says
        (folder / "manifest.json").write_text(json.dumps(manifest))
    return root


async def session(url: str, frames: np.ndarray, seconds: float, t0: float) -> dict:
    """One controller: sends on its schedule, reads forecasts; what it saw."""
    stream = ReconnectingStream(url, stride=STRIDE, encoding="binary")
    ready = await stream.start()
    n_messages = int(seconds * RATE_HZ / CHUNK)
    scheduled = t0 + np.arange(n_messages) * CHUNK / RATE_HZ
    last_seq = n_messages * CHUNK - 1
    seen = {"forecasts": 0, "stale_replaced": 0, "stale_at_s": [], "errors": Counter(), "reconnects": 0, "versions": [ready.version], "latency_ms": []}

    async def send() -> None:
        for k in range(n_messages):
            await asyncio.sleep(max(0.0, scheduled[k] - time.perf_counter()))
            rows = np.arange(k * CHUNK, (k + 1) * CHUNK) % len(frames)
            await stream.send_frames(frames[rows], seq=k * CHUNK)

    async def receive() -> None:
        while True:
            try:
                message = await stream.recv(timeout=5.0)
            except KneecastError as error:
                seen["errors"][error.code] += 1
                continue
            except (asyncio.TimeoutError, StopAsyncIteration):
                return
            if isinstance(message, Reconnected):
                seen["reconnects"] += 1
                seen["versions"].append(message.ready.version)
            elif isinstance(message, Prediction):
                seen["forecasts"] += 1
                seen["stale_replaced"] += message.stale_replaced
                if message.stale_replaced:  # when in the run (s from its start) a window was replaced
                    seen["stale_at_s"].append(round(message.seq / RATE_HZ, 2))
                seen["latency_ms"].append((message.received_at - scheduled[message.seq // CHUNK]) * 1e3)
                if message.seq + STRIDE > last_seq:
                    return

    receiving = asyncio.create_task(receive())
    await send()
    await asyncio.wait([receiving], timeout=5.0)
    receiving.cancel()
    await stream.close()
    seen["expected"] = (n_messages * CHUNK - ready.seq_len) // STRIDE + 1
    return seen


async def deploy(http_url: str, model: str, seconds: float, t0: float) -> list[dict]:
    """The actions at their times: what each answered."""
    done = []
    async with httpx.AsyncClient(base_url=http_url, timeout=60) as client:
        for fraction, route, version in ACTIONS:
            await asyncio.sleep(max(0.0, t0 + fraction * seconds - time.perf_counter()))
            began = time.perf_counter()
            answer = await client.post(f"/v2/repository/models/{model}/{route}", json={"parameters": {"version": version}})
            done.append({"at_s": round(began - t0, 2), "action": f"{route} {version}", "status": answer.status_code,
                         "answer": answer.json(), "took_s": round(time.perf_counter() - began, 3)})  # fmt: skip
    return done


async def run(ws_url: str, http_url: str, frames: np.ndarray, sessions: int, seconds: float, model: str, with_deploy: bool) -> dict:
    t0 = time.perf_counter() + 0.5
    starts = [t0 + i * CHUNK / RATE_HZ / sessions for i in range(sessions)]  # staggered over a period
    tasks = [session(ws_url, frames, seconds, start) for start in starts]
    if with_deploy:
        tasks.append(deploy(http_url, model, seconds, t0))
    results = await asyncio.gather(*tasks)
    seen, actions = (results[:-1], results[-1]) if with_deploy else (results, [])
    latency = np.concatenate([s["latency_ms"] for s in seen])
    errors = sum((s["errors"] for s in seen), Counter())
    return {"forecasts": sum(s["forecasts"] for s in seen), "expected_forecasts": sum(s["expected"] for s in seen),
            "lost_forecasts": sum(s["expected"] - s["forecasts"] for s in seen),
            "stale_replaced": sum(s["stale_replaced"] for s in seen), "stale_at_s": sorted(t for s in seen for t in s["stale_at_s"]),
            "errors": dict(errors),
            "reconnects": sum(s["reconnects"] for s in seen), "versions": [s["versions"] for s in seen],
            "latency_ms": {"p50": float(np.percentile(latency, 50)), "p99": float(np.percentile(latency, 99))},
            "actions": actions}  # fmt: skip


def measure(sessions: int = 4, seconds: float = 20.0, model: str = "focalgatednet") -> dict:
    with tempfile.TemporaryDirectory() as scratch:
        root = scratch_repository(Path(scratch) / "models", model)
        serve = ["--model-repository", str(root), "--model", f"{model}:1", "--model-control", "explicit"]
        with ServerProcess(serve) as server:
            manifest = json.loads((root / model / "1" / "manifest.json").read_text())
            frames = frame_data(len(manifest["channels"]), seconds=min(seconds, 30.0))
            runs = {name: asyncio.run(run(server.ws_url, server.http_url, frames, sessions, seconds, model, name == "deploy"))
                    for name in ("before", "deploy", "after")}  # fmt: skip
    around = (runs["before"]["latency_ms"]["p99"] + runs["after"]["latency_ms"]["p99"]) / 2
    deployed = runs["deploy"]
    lost_around = max(runs["before"]["lost_forecasts"], runs["after"]["lost_forecasts"])
    return {"sessions": sessions, "seconds": seconds, "model": model, "runs": runs,
            "goals": {"lost_beyond_the_runs_around": deployed["lost_forecasts"] - lost_around,
                      "no_forecast_lost": deployed["lost_forecasts"] <= lost_around, "no_error": not deployed["errors"],
                      "p99_ratio_to_runs_around": deployed["latency_ms"]["p99"] / around,
                      "p99_within_1_5x": deployed["latency_ms"]["p99"] <= 1.5 * around}}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kneecast.loadtest.deploy", description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each of the three runs (default 20)")
    parser.add_argument("--model", default="focalgatednet", help="a model of the bundled repository (default focalgatednet)")
    parser.add_argument("--out", type=Path, help="write the figures to this JSON file")
    args = parser.parse_args(argv)
    record_command(argv if argv is not None else sys.argv[1:], program=("python", "-m", "kneecast.loadtest.deploy"))
    figures = measure(args.sessions, args.seconds, args.model)
    for name, r in figures["runs"].items():
        print(f"{name:>6}: {r['forecasts']}/{r['expected_forecasts']} forecasts ({r['stale_replaced']} windows replaced as stale), errors {r['errors'] or 'none'}, "
              f"reconnects {r['reconnects']}, p50 {r['latency_ms']['p50']:.2f} ms, p99 {r['latency_ms']['p99']:.2f} ms")
    for action in figures["runs"]["deploy"]["actions"]:
        print(f"        {action['at_s']:>5.1f} s {action['action']}: {action['status']} in {action['took_s']:.3f} s")
    print(f"goals: {figures['goals']}")
    if args.out:
        write_json(figures, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
