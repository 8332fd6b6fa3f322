"""What do intervals and live scoring cost the server? One question, one script.

Three ways side by side: `off`, a server with live scoring off (`--no-live-scoring`) and plain
sessions, the way the service ran before intervals existed; `scoring`, a server with today's
defaults and plain sessions (what every session pays now: each forecast scored for the live
accuracy series); `trust`, the same server with sessions that ask for a 90 % interval and notices
(the online update, the degraded-forecast checks, the interval in every prediction). One session at
a time streams the same recording in lock-step (each message after the answer to the last: every
window forecast, none stale), the three in turn for --rounds rounds, so drift in the machine hits
all alike. The figure is the server process's CPU time (from /proc) per forecast; the client's work
is not in it. Each mode's extra share is the median over rounds of its ratio to `off` in the same
round.

Usage: python -m kneecast.loadtest.trust_cost --out docs/results/performance/trust-cost.json
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
from pathlib import Path

import numpy as np

from kneecast import provenance
from kneecast.clients.stream import Prediction, StreamClient
from kneecast.gait.synth import generate_trials
from kneecast.loadtest.report import cpu_label, machine, write_json
from kneecast.loadtest.server_process import CpuMeter, ServerProcess

MODES = {"off": ("off", {}), "scoring": ("on", {}), "trust": ("on", {"intervals": [0.9], "notices": True})}  # server, start
SERVERS = {"off": ["--no-live-scoring"], "on": []}
CHUNK = 10  # frames per message: a window per message at stride 10


async def lockstep(url: str, frames: np.ndarray, start: dict) -> int:
    """Stream `frames` in CHUNK-frame messages, each after the last one's answer; returns forecasts."""
    forecasts = 0
    async with StreamClient(url) as client:
        await client.start(stride=CHUNK, encoding="binary", **start)
        for k in range(0, len(frames) - CHUNK + 1, CHUNK):
            await client.send_frames(frames[k : k + CHUNK], seq=k)
            while True:  # a notice may come before the message's own answer
                message = await client.recv(timeout=30.0)
                if message.type in ("prediction", "warming"):
                    break
            forecasts += isinstance(message, Prediction)
    return forecasts


def measure(seconds: float, rounds: int, models: str) -> dict:
    frames = np.concatenate([t.data for t in generate_trials(subjects=1, minutes=seconds / 60 / 4 + 0.05, seed=3)])[: int(seconds * 1000)]
    runs = {mode: [] for mode in MODES}
    servers = {name: ServerProcess(extra_args=["--model-repository", models, *args]) for name, args in SERVERS.items()}
    with servers["off"], servers["on"]:
        for mode, (server, start) in MODES.items():  # warm up: the first session pays for lazy set-up
            asyncio.run(lockstep(servers[server].ws_url, frames[:2000], start))
        for _ in range(rounds):
            for mode, (server, start) in MODES.items():
                meter = CpuMeter(servers[server].pid)
                meter.start()
                forecasts = asyncio.run(lockstep(servers[server].ws_url, frames, start))
                cpu = meter.stop()
                runs[mode].append({"forecasts": forecasts, "server_cpu_ms_per_forecast": round(1e3 * cpu["cpu_seconds"] / forecasts, 4),
                                   "server_cpu": cpu})  # fmt: skip
    cost = {mode: [r["server_cpu_ms_per_forecast"] for r in runs[mode]] for mode in MODES}
    return {"question": __doc__.splitlines()[0], "machine": machine(), "frames_per_run": int(len(frames)), "rounds": rounds,
            "modes": {"off": "server --no-live-scoring, plain sessions", "scoring": "server defaults, plain sessions",
                      "trust": "server defaults, sessions with intervals [0.9] and notices"},
            "runs": runs, "median_server_cpu_ms_per_forecast": {mode: statistics.median(c) for mode, c in cost.items()},
            "extra_share": {mode: round(statistics.median(a / b - 1.0 for a, b in zip(cost[mode], cost["off"])), 4)
                            for mode in ("scoring", "trust")}}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kneecast.loadtest.trust_cost", description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds of 1 kHz recording per run (default 30)")
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds (default 5)")
    parser.add_argument("--models", default="models", help="model repository (default: models)")
    args = parser.parse_args(argv)
    provenance.record_command(sys.argv[1:] if argv is None else argv, program=("python", "-m", "kneecast.loadtest.trust_cost"))
    result = measure(args.seconds, args.rounds, args.models)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(result, out)
    m, extra = result["median_server_cpu_ms_per_forecast"], result["extra_share"]
    print(f"{cpu_label(result['machine'])}: server CPU per forecast, median of {args.rounds}: off {m['off']:.3f} ms, "
          f"scoring {m['scoring']:.3f} ms ({100 * extra['scoring']:+.1f} %), trust {m['trust']:.3f} ms ({100 * extra['trust']:+.1f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
