"""`kneecast loadtest --chaos`: healthy real-time sessions, measured as `loadtest` measures them,
while a hostile mix attacks the same server; the server's RSS, open fds and readiness sampled
throughout (docs/deploy.md, "Soak and chaos").

The hostile mix runs in its own process, so its work never delays the healthy sessions' sender
and skews their latency; the sampler is a thread. That process runs under Linux's SCHED_IDLE policy
(`--hostile-priority`, default idle): the attackers it stands for run on other machines and take no CPU
from the server. On this one, at the server's priority, its own bursts (20 connections at once) took a
core from the server it attacks; at nice 19 a server thread that woke could still wait for the mix's
running slice to end; under SCHED_IDLE any other thread's wake-up preempts it at once.
Each hostile actor loops until the run ends:

- `slow_reader`: a started session streaming at 1 kHz that reads one message a second;
- `disconnect`: start, stream 200 frames, drop the TCP connection without a close frame;
- `garbage`: random bytes, broken JSON, unknown types, wrong-length binary frames;
- `oversize`: one message over `max_message_bytes` (the server closes with 1009);
- `nan`: a started session streaming frames with NaN in them;
- `session_flood`: bursts of 20 sessions opened, started and closed at once;
- `half_open`: a WebSocket that never sends, never reads, never closes, or a TCP connection that
  sends half a handshake and stalls.

With `newcomers`, a legitimate controller also connects a quarter into each mix phase and streams for
up to NEWCOMER_S, from a process of its own at the healthy sessions' priority: its first
NEWCOMER_FIRST_S are tallied apart, as the server's probation (a new session's windows yield to the
established ones') must not starve a controller that connects or reconnects during an attack.

Against a server on loopback the mix connects from its own address (HOSTILE_ADDRESS), as an attacker
is another host than the controllers: the server's per-address connection budget
(`--max-connection-rate`) then applies to it and not to the healthy sessions.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import multiprocessing
import os
import re
import struct
import threading
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from kneecast.clients.http import http_base, models
from kneecast.loadtest import report
from kneecast.loadtest.load_generator import (
    FramePayloads, LoadConfig, Phase, Timeline, latency_split, new_histogram, run_session, summarise,
)
from kneecast.loadtest.server_process import CpuMeter, cpu_seconds, machine_cpu_ticks
from kneecast.loadtest.stream_load import cpu_per_forecast, delivered, main_thread_cpu_seconds, measure, stream_frames, target

# The mix: how many of each actor run at once.
DEFAULT_MIX = {"slow_reader": 2, "disconnect": 2, "garbage": 1, "oversize": 1, "nan": 1, "session_flood": 1, "half_open": 4}
# The soak's goals (issue 12): what `goals` checks.
MAX_RSS_GROWTH = 0.05
MAX_P99_RATIO = 1.5
MIN_HEALTHY_DELIVERED = 0.995
KEEPALIVE_TIMEOUT = "keepalive ping timeout"  # the reason uvicorn closes a peer that left a ping unanswered with
HOSTILE_ADDRESS = "127.0.0.2"  # Linux routes all of 127.0.0.0/8 to loopback
IDLE_PRIORITY = "idle"  # the mix's process under SCHED_IDLE: CPU time no other thread wants
MIX_LEAD_S = 3.0  # from the chaos run's set-up to its clock's start: the mix's process starts, the healthy sessions connect
SETTLE_S = 3.0  # the start of a quiet phase after a mix phase not tallied: the mix's last connections are closing
NEWCOMER_S = 8.0  # how long each newcomer streams, at most
NEWCOMER_FIRST_S = 5.0  # a newcomer's first seconds, tallied apart: the server's default probation_s
NEWCOMER_CONNECT_S = 0.3  # a newcomer connects and starts this long before its first frame is due
# Codes that mean the server itself failed, whoever saw them.
INTERNAL_CODES = ("internal_error", "inference_failed")


def parse_mix(text: str | None) -> dict[str, int]:
    """"slow_reader=2,nan=1" -> counts (actors not named: 0); None: the default mix."""
    if not text:
        return dict(DEFAULT_MIX)
    mix = {}
    for part in text.split(","):
        name, _, count = part.partition("=")
        name = name.strip()
        if name not in ACTORS or not count.strip().isdigit():
            raise ValueError(f"--mix: {part!r} is not ACTOR=COUNT with ACTOR one of {', '.join(ACTORS)}")
        mix[name] = int(count)
    return mix


# --- the hostile actors (run in the mix's own process) ---------------------------------------------------


@dataclasses.dataclass
class Tally:
    """What the hostile side saw: server error codes, close codes, connections made and refused."""

    codes: Counter = dataclasses.field(default_factory=Counter)
    closes: Counter = dataclasses.field(default_factory=Counter)
    connections: int = 0
    refused: int = 0

    def message(self, data) -> None:
        if isinstance(data, str) and data.startswith('{"type":"error"'):
            self.codes[json.loads(data)["code"]] += 1

    def closed(self, error: ConnectionClosed) -> None:
        close = error.rcvd
        if close is None:
            self.closes["no close frame"] += 1
        else:  # 1011 is also the keepalive's "the peer read too slowly to answer a ping": not an internal error
            self.closes[f"{close.code} {KEEPALIVE_TIMEOUT}" if close.reason == KEEPALIVE_TIMEOUT else str(close.code)] += 1


class Hostile:
    """Shared by the actors: the URL, the model's shape, when the mix runs and the tally."""

    def __init__(self, url: str, token: str | None, n_channels: int, max_message_bytes: int, windows: list[tuple[float, float]]):
        self.url, self.n_channels, self.max_message_bytes = url, n_channels, max_message_bytes
        self.windows = windows  # [(on, off)], time.monotonic() seconds: when the mix runs
        self.headers = {"Authorization": f"Bearer {token}"} if token else None  # hostile, but let in
        host = urlsplit(url).hostname
        self.local_addr = (HOSTILE_ADDRESS, 0) if host in ("127.0.0.1", "localhost") else None
        self.tally = Tally()
        self.rng = np.random.default_rng(0)
        self.half_opened = 0

    @property
    def until(self) -> float:
        """The end of the mix window running now (0 between windows)."""
        now = time.monotonic()
        return next((off for on, off in self.windows if on <= now < off), 0.0)

    def running(self) -> bool:
        return self.until > 0.0

    def frames(self, seq: int, n: int = 10, nan: bool = False) -> bytes:
        data = self.rng.standard_normal((n, self.n_channels)).astype("<f4")
        if nan:
            data[self.rng.integers(n), self.rng.integers(self.n_channels)] = np.nan
        return struct.pack("<QI", seq, n) + data.tobytes()

    async def session(self, **kwargs):
        self.tally.connections += 1
        return await connect(self.url, open_timeout=5, compression=None, max_size=None, additional_headers=self.headers,
                             local_addr=self.local_addr, **kwargs)  # fmt: skip

    async def started(self, **kwargs):
        ws = await self.session(**kwargs)
        await ws.send(json.dumps({"type": "start", "encoding": "binary"}))
        return ws

    async def forever(self, attack) -> None:
        """In each window of the mix, one attack after another until the window ends, counting how
        each connection ended."""
        for on, _ in self.windows:
            await asyncio.sleep(max(0.0, on - time.monotonic()))
            while self.running():
                try:
                    await attack()
                except ConnectionClosed as error:
                    self.tally.closed(error)
                except (OSError, InvalidHandshake, asyncio.TimeoutError):
                    self.tally.refused += 1
                    await asyncio.sleep(0.1)

    async def drain(self, ws, seconds: float) -> None:
        """Read (and tally) what the server sends for `seconds`."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                self.tally.message(await asyncio.wait_for(ws.recv(), left))
            except asyncio.TimeoutError:
                return

    async def slow_reader(self) -> None:
        async with await self.started(max_queue=1) as ws:
            for k in range(3000):  # 30 s of frames at 1 kHz, one message read per second
                await ws.send(self.frames(10 * k))
                if k % 100 == 0:
                    self.tally.message(await ws.recv())
                await asyncio.sleep(0.01)
                if not self.running():
                    return

    async def disconnect(self) -> None:
        ws = await self.started()
        for k in range(20):
            await ws.send(self.frames(10 * k))
            await asyncio.sleep(0.01)
        ws.transport.abort()  # no close frame: the server sees the TCP connection die
        await asyncio.sleep(0.05)

    async def garbage(self) -> None:
        async with await self.session() as ws:
            junk = [os.urandom(int(self.rng.integers(1, 300))), b"\xff" * 11, "{not json", '{"type": "warp"}', "[1, 2]",
                    '{"type": "frames", "seq": -1, "data": [[1]]}', '{"type": "start", "stride": 0}']
            for message in junk:
                await ws.send(message)
            await ws.send(json.dumps({"type": "start", "encoding": "binary"}))
            await ws.send(struct.pack("<QI", 0, 10) + b"\0" * 17)  # wrong length for 10 frames
            await ws.send(self.frames(0)[:-4])
            await self.drain(ws, 0.3)

    async def oversize(self) -> None:
        async with await self.started() as ws:
            await ws.send(b"\0" * int(1.5 * self.max_message_bytes))
            await self.drain(ws, 2.0)

    async def nan(self) -> None:
        async with await self.started() as ws:
            for k in range(200):
                await ws.send(self.frames(10 * k, nan=True))
                await asyncio.sleep(0.01)
            await self.drain(ws, 0.2)

    async def session_flood(self) -> None:
        async def one():
            try:
                async with await self.started() as ws:
                    await self.drain(ws, 0.05)
            except ConnectionClosed as error:
                self.tally.closed(error)

        await asyncio.gather(*(one() for _ in range(20)))
        await asyncio.sleep(0.5)

    async def half_open(self) -> None:
        self.half_opened += 1
        if self.half_opened % 2:  # alternately: a silent WebSocket, a stalled handshake
            ws = await self.session(ping_interval=None)
            ws.transport.pause_reading()  # never reads, never sends, never closes
            await asyncio.sleep(min(10.0, max(0.0, self.until - time.monotonic())))
            ws.transport.abort()
            return
        parts = urlsplit(self.url)
        reader, writer = await asyncio.open_connection(parts.hostname, parts.port, local_addr=self.local_addr)
        self.tally.connections += 1
        writer.write(f"GET {parts.path} HTTP/1.1\r\nHost: {parts.netloc}\r\nUpgrade: websocket\r\n".encode())
        await writer.drain()  # the rest of the handshake never comes
        try:
            await asyncio.wait_for(reader.read(), min(10.0, max(0.1, self.until - time.monotonic())))
        except asyncio.TimeoutError:
            pass
        writer.transport.abort()


ACTORS = ("slow_reader", "disconnect", "garbage", "oversize", "nan", "session_flood", "half_open")


async def hostile_mix(url: str, token: str | None, mix: dict[str, int], windows: list[tuple[float, float]], n_channels: int,
                      max_message_bytes: int) -> dict:
    """The mix's actors, running in each (on, off) window of time.monotonic() seconds."""
    hostile = Hostile(url, token, n_channels, max_message_bytes, windows)
    tasks = [hostile.forever(getattr(hostile, name)) for name, count in mix.items() for _ in range(count)]
    await asyncio.wait_for(asyncio.gather(*tasks), windows[-1][1] - time.monotonic() + 30)
    tally = hostile.tally
    return {"codes": dict(tally.codes), "closes": dict(tally.closes), "connections": tally.connections, "refused": tally.refused}


def parse_hostile_priority(text: str) -> str | int:
    """`--hostile-priority`: "idle" (SCHED_IDLE) or N, a nice increment of 0-19 under the normal policy."""
    if text == IDLE_PRIORITY:
        return text
    if text.isdigit() and int(text) <= 19:
        return int(text)
    raise ValueError(f"--hostile-priority: {text!r} is neither {IDLE_PRIORITY!r} nor a nice increment 0-19")


def lower_this_process(priority: str | int) -> dict:
    """Lower the calling process (its main thread, and the threads it starts later) to `priority`, and
    say what it got: SCHED_IDLE where the OS has it (elsewhere nice 19 stands in), or nice N."""
    if priority == IDLE_PRIORITY and hasattr(os, "SCHED_IDLE"):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    else:
        os.nice(19 if priority == IDLE_PRIORITY else priority)
    idle = hasattr(os, "SCHED_IDLE") and os.sched_getscheduler(0) == os.SCHED_IDLE
    return {"policy": IDLE_PRIORITY if idle else "normal", "niceness": os.nice(0)}


def run_hostile_mix(priority: str | int, *args) -> dict:
    """Entry point of the mix's process, lowered to `priority` first; its own CPU use is reported,
    since it shares the machine with the server."""
    scheduled = lower_this_process(priority)
    meter = CpuMeter(os.getpid())
    meter.start()
    result = asyncio.run(hostile_mix(*args))
    return {**result, "cpu": meter.stop(), **scheduled}


def actor_costs(mix: dict[str, int], seconds: float, server_args: list[str], out_dir: Path) -> dict:
    """What each actor of the mix costs the server on its own: a fresh server per actor, the actor (at its
    count) alone for `seconds`, the server's CPU over that time (cores) and per connection made. Writes
    actor-cost.json and actor-cost.md."""
    from kneecast.loadtest.server_process import ServerProcess

    out_dir.mkdir(parents=True, exist_ok=True)
    rows, shape = [], None  # shape: (channels, max_message_bytes), the same for every server of these args
    for name, count in mix.items():
        if not count:
            continue
        with ServerProcess(server_args, log_path=out_dir / f"server-{name}.log") as server:
            if shape is None:
                shape = len(models(server.http_url)[0]["manifest"]["channels"]), server_limits(server.http_url, None)
            meter = CpuMeter(server.pid)
            meter.start()
            now = time.monotonic()
            tally = asyncio.run(hostile_mix(server.ws_url, None, {name: count}, [(now, now + seconds)], *shape))
            cpu = meter.stop()
        rows.append({"actor": name, "count": count, "server_cores": cpu["cores_used"], "connections": tally["connections"],
                     "server_ms_per_connection": round(1e3 * cpu["cpu_seconds"] / max(1, tally["connections"]), 2),
                     "closes": tally["closes"], "codes": tally["codes"]})  # fmt: skip
    result = {"seconds": seconds, "server_args": server_args, "machine": report.machine(), "actors": rows}
    report.write_json(result, out_dir / "actor-cost.json")
    lines = [f"Server CPU per hostile actor, each alone for {seconds:g} s against a fresh server"
             f" (`{' '.join(server_args) or 'defaults'}`); on {report.cpu_label(result['machine'])}", "",
             "| actor | count | server CPU (cores) | connections | server CPU ms / connection |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {r['actor']} | {r['count']} | {r['server_cores']:.3f} | {r['connections']} | {r['server_ms_per_connection']:.2f} |" for r in rows]
    (out_dir / "actor-cost.md").write_text("\n".join(lines) + "\n")
    return result


# --- legitimate newcomers (run in a process of their own) ------------------------------------------------


def newcomer_slots(phases: list[Phase]) -> list[tuple[float, float]]:
    """(first frame due, seconds) of each mix phase's newcomer: a quarter into the phase, once the
    mix runs, for NEWCOMER_S or what is left of the phase."""
    slots = []
    for phase in phases:
        if phase.name.startswith("mix"):
            start = phase.start + (phase.end - phase.start) / 4
            slots.append((start, min(NEWCOMER_S, phase.end - start)))
    return slots


def run_newcomers(config: LoadConfig, frames: np.ndarray, slots: list[tuple[float, float]]) -> list[dict]:
    """Entry point of the newcomers' process: one session per slot (time.monotonic() seconds), timed
    as the healthy sessions are, its first NEWCOMER_FIRST_S tallied apart ("first") from the rest ("after")."""
    return asyncio.run(newcomers(config, frames, slots))


async def newcomers(config: LoadConfig, frames: np.ndarray, slots: list[tuple[float, float]]) -> list[dict]:
    payloads = FramePayloads(frames, config.chunk, config.encoding)
    to_perf = time.perf_counter() - time.monotonic()
    rows = []
    for start, seconds in slots:
        t0 = start + to_perf
        await asyncio.sleep(max(0.0, t0 - NEWCOMER_CONNECT_S - time.perf_counter()))
        first = min(NEWCOMER_FIRST_S, seconds)
        parts = [Phase("first", t0, t0 + first)] + ([Phase("after", t0 + first, t0 + seconds)] if seconds > first else [])
        timeline = Timeline(parts)
        session = dataclasses.replace(config, sessions=1, duration_s=seconds)
        result = await run_session(session, payloads, t0, new_histogram(), new_histogram(), timeline)
        rows.append({"errors": dict(result.errors), **timeline.summaries()})
    return rows


def newcomer_figures(rows: list[dict]) -> dict:
    """The newcomers' delivery in their first seconds and after, summed over them, and each one's p99."""
    errors = Counter()
    for row in rows:
        errors.update(row["errors"])
    figures = {"sessions": len(rows), "first_s": NEWCOMER_FIRST_S, "errors": dict(errors)}
    for part in ("first", "after"):
        parts = [row[part] for row in rows if part in row]
        forecasts, expected = sum(p["forecasts"] for p in parts), sum(p["expected_forecasts"] for p in parts)
        figures[part] = {"forecasts": forecasts, "expected_forecasts": expected,
                         "delivered": forecasts / expected if expected else None, "p99_ms": [p["latency_ms"]["p99"] for p in parts]}
    return figures


# --- sampling the server ----------------------------------------------------------------------------------


def process_memory(pid: int) -> tuple[float, int]:
    """(RSS in MiB, open file descriptors) of a process, from /proc."""
    with open(f"/proc/{pid}/status") as f:
        rss_kib = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return rss_kib / 1024.0, len(os.listdir(f"/proc/{pid}/fd"))


class Sampler(threading.Thread):
    """Every `interval_s`: readiness (GET /v2/health/ready), the machine's CPU ticks (the hypervisor's
    steal among them) and, for a local server, RSS, fds and CPU time (all of it, and its event loop's);
    `t_s` counts from `t0` (perf_counter), the run's start."""

    def __init__(self, http_url: str, pid: int | None, interval_s: float, t0: float):
        super().__init__(name="kneecast-chaos-sampler", daemon=True)
        self.http_url, self.pid, self.interval_s, self.t0 = http_url, pid, interval_s, t0
        self.samples: list[dict] = []
        self.stopping = threading.Event()

    def run(self) -> None:
        with httpx.Client(timeout=2.0) as http:
            while not self.stopping.is_set():
                sample = {"t_s": round(time.perf_counter() - self.t0, 3), "machine_ticks": machine_cpu_ticks()}
                if self.pid:
                    sample["server_cpu_s"], sample["loop_cpu_s"] = cpu_seconds(self.pid), main_thread_cpu_seconds(self.pid)
                try:
                    sample["ready"] = http.get(f"{self.http_url}/v2/health/ready").status_code == 200
                except httpx.HTTPError:
                    sample["ready"] = False
                if self.pid:
                    sample["rss_mib"], sample["open_fds"] = process_memory(self.pid)
                self.samples.append(sample)
                self.stopping.wait(self.interval_s)

    def stop(self) -> list[dict]:
        self.stopping.set()
        self.join()
        return self.samples


def rss_growth(samples: list[dict], warmup_s: float) -> float | None:
    """RSS at the end (median of the last quarter of the samples after warm-up) over RSS just after
    warm-up (median of the first quarter), minus 1."""
    after = [s["rss_mib"] for s in samples if "rss_mib" in s and s["t_s"] >= warmup_s]
    if len(after) < 4:
        return None
    quarter = len(after) // 4
    return float(np.median(after[-quarter:]) / np.median(after[:quarter]) - 1.0)


# --- the run ----------------------------------------------------------------------------------------------


def internal_errors(result: dict, server_log: Path | None) -> dict:
    counters = result["server_metrics"]["counters"]
    by_server = sum(v for k, v in counters.items() if any(f"code={c}" in k for c in INTERNAL_CODES))
    hostile = result["hostile"]
    seen = sum(hostile["codes"].get(c, 0) for c in INTERNAL_CODES) + hostile["closes"].get("1011", 0)
    tracebacks = None
    if server_log is not None and server_log.exists():
        tracebacks = len(re.findall(r"^Traceback", server_log.read_text(errors="replace"), flags=re.M))
    return {"server_counters": by_server, "seen_by_clients": seen, "server_log_tracebacks": tracebacks,
            "total": by_server + seen + (tracebacks or 0)}


def goals(result: dict, baseline: dict | None) -> dict:
    """Issue 12's soak goals, each as {value, limit, met}."""
    p99 = result["latency_ms"]["p99"]
    base_p99 = baseline["latency_ms"]["p99"] if baseline else None
    ratio = p99 / base_p99 if p99 and base_p99 else None
    growth = result["rss_growth"]
    checks = {
        "internal_errors": (result["internal_errors"]["total"], 0, result["internal_errors"]["total"] == 0),
        "rss_growth_after_warmup": (growth, MAX_RSS_GROWTH, growth is not None and growth <= MAX_RSS_GROWTH),
        "healthy_p99_over_baseline": (ratio, MAX_P99_RATIO, ratio is not None and ratio <= MAX_P99_RATIO),
        "healthy_delivered": (delivered(result), MIN_HEALTHY_DELIVERED, delivered(result) >= MIN_HEALTHY_DELIVERED),
        "ready_throughout": (result["ready_fraction"], 1.0, result["ready_fraction"] == 1.0),
    }
    return {name: {"value": value, "limit": limit, "met": bool(met)} for name, (value, limit, met) in checks.items()}


def settle_seconds(quiet_s: float) -> float:
    """How much of a quiet phase after a mix phase is not tallied: SETTLE_S, at most a quarter of it."""
    return min(SETTLE_S, quiet_s / 4)


def plan(start_at: float, baseline_s: float, mix_s: float, cycles: int) -> list[Phase]:
    """The run's timeline from `start_at` (perf_counter): `cycles` times the healthy load alone for
    baseline_s / cycles ("quiet-i"), then with the mix for mix_s / cycles ("mix-i"). A quiet phase after
    a mix phase is tallied from `settle_seconds` after the mix stopped, while the mix's last connections
    close, so that they never count as the load without the mix."""
    quiet_s, mix_s = baseline_s / cycles, mix_s / cycles
    settle_s = settle_seconds(quiet_s)
    phases, t = [], start_at
    for i in range(1, cycles + 1):
        if quiet_s > 0:
            phases.append(Phase(f"quiet-{i}", t + (settle_s if i > 1 else 0.0), t + quiet_s))
            t += quiet_s
        phases.append(Phase(f"mix-{i}", t, t + mix_s))
        t += mix_s
    return phases


def sampled_within(samples: list[dict], windows: list[tuple[float, float]]):
    """The pairs of consecutive samples whose interval lies inside one of `windows` (run seconds)."""
    return [(a, b) for a, b in zip(samples, samples[1:]) if any(lo <= a["t_s"] and b["t_s"] <= hi for lo, hi in windows)]


def steal_within(samples: list[dict], windows: list[tuple[float, float]]) -> float | None:
    """The share of the machine's CPU time the hypervisor stole over the sampled intervals inside `windows`."""
    pairs = [(a["machine_ticks"], b["machine_ticks"]) for a, b in sampled_within(samples, windows)
             if a["machine_ticks"] and b["machine_ticks"]]
    stolen, ticks = sum(b[0] - a[0] for a, b in pairs), sum(b[1] - a[1] for a, b in pairs)
    return stolen / ticks if ticks > 0 else None


def phase_figures(run: dict, phase_tallies: dict, phases: list[Phase], samples: list[dict], start_at: float) -> tuple[dict, object]:
    """The healthy load's figures over `phases` (one kind, quiet or mix), shaped like a `measure` result,
    and their latency histogram. Server CPU: over the samples' intervals lying inside those phases."""
    histogram, in_server, outside_server = new_histogram(), new_histogram(), new_histogram()
    for phase in phases:
        tally = phase_tallies[phase.name]
        histogram.add(tally.histogram)
        in_server.add(tally.in_server)
        outside_server.add(tally.outside_server)
    tallies = [run["phases"][phase.name] for phase in phases]
    seconds = sum(t["seconds"] for t in tallies)
    forecasts, expected = sum(t["forecasts"] for t in tallies), sum(t["expected_forecasts"] for t in tallies)
    errors = Counter()
    for t in tallies:
        errors.update(t["errors"])
    figures = {"config": {**run["config"], "duration_s": seconds}, "latency_ms": summarise(histogram),
               "forecasts": forecasts, "expected_forecasts": expected, "missing_forecasts": expected - forecasts,
               "stale_replaced": sum(t["stale_replaced"] for t in tallies), "forecasts_per_s": forecasts / seconds,
               "errors": dict(errors), **latency_split(in_server, outside_server), "server_cpu": None, "server_cpu_ms_per_forecast": None}
    inside = [(p.start - start_at, p.end - start_at) for p in phases]
    cpu = loop = wall = 0.0
    for a, b in sampled_within(samples, inside):
        if "server_cpu_s" in a:
            cpu, loop, wall = cpu + b["server_cpu_s"] - a["server_cpu_s"], loop + b["loop_cpu_s"] - a["loop_cpu_s"], wall + b["t_s"] - a["t_s"]
    figures["host_steal"] = steal_within(samples, inside)
    if wall > 0:
        cores = cpu / wall
        figures["server_cpu"] = {"cpu_seconds": round(cores * seconds, 3), "wall_seconds": seconds, "cores_used": round(cores, 3),
                                 "cores_available": os.cpu_count(), "sampled_seconds": round(wall, 3)}
        figures["server_cpu_ms_per_forecast"] = cpu_per_forecast(figures["server_cpu"], loop / wall * seconds, forecasts)
    return figures, histogram


def cycle_rows(run: dict, phases: list[Phase], samples: list[dict], start_at: float) -> list[dict]:
    """Each cycle's healthy p99 alone and with the mix, and the host's steal in each: how far the ratio
    moves with the machine."""
    steal = {p.name: steal_within(samples, [(p.start - start_at, p.end - start_at)]) for p in phases}
    rows = []
    for i in range(1, sum(p.name.startswith("mix") for p in phases) + 1):
        quiet, mix = run["phases"].get(f"quiet-{i}"), run["phases"][f"mix-{i}"]
        quiet_p99, mix_p99 = quiet and quiet["latency_ms"]["p99"], mix["latency_ms"]["p99"]
        rows.append({"cycle": i, "quiet_p99_ms": quiet_p99, "mix_p99_ms": mix_p99,
                     "ratio": mix_p99 / quiet_p99 if quiet_p99 and mix_p99 else None,
                     "quiet_host_steal": steal.get(f"quiet-{i}"), "mix_host_steal": steal[f"mix-{i}"]})
    return rows


def chaos(config: LoadConfig, out_dir: Path, url: str | None, server_args: list[str], mix: dict[str, int],
          baseline_s: float = 30.0, sample_interval_s: float = 1.0, cycles: int = 1, warmup_fraction: float = 0.2,
          *, hostile_priority: str | int, with_newcomers: bool = False) -> dict:
    """The healthy load, continuously, for `baseline_s` + `config.duration_s`, on one server; the
    hostile mix runs for `config.duration_s` of it. `cycles` alternates: the load alone for
    baseline_s / cycles, then with the mix for duration_s / cycles, so that on a machine whose speed
    drifts the two are measured side by side (cycles 1: all the baseline first). The result's
    latency, delivery and server CPU are the mix phases'; "baseline" holds the same for the phases
    without it (0 s: none). Writes chaos.json, chaos.md, chaos.png (healthy latency, with and without
    the mix) and chaos-server.png (RSS, fds, readiness, the mix's phases shaded). The mix's process
    runs at `hostile_priority` (IDLE_PRIORITY, or a nice increment). `with_newcomers`: a legitimate
    newcomer in each mix phase as well (newcomer_slots), its figures in "newcomers"."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with target(url, out_dir, server_args) as (ws_url, pid):
        frames = stream_frames(ws_url, config.token)
        base = http_base(ws_url)
        max_bytes = server_limits(base, config.token)
        start_at = time.perf_counter() + MIX_LEAD_S
        phases = plan(start_at, baseline_s, config.duration_s, cycles)
        to_monotonic = time.monotonic() - time.perf_counter()  # the mix's process keeps time.monotonic()
        windows = [(p.start + to_monotonic, p.end + to_monotonic) for p in phases if p.name.startswith("mix")]
        run_config = dataclasses.replace(config, url=ws_url, duration_s=baseline_s + config.duration_s)
        sampler = Sampler(base, pid, sample_interval_s, start_at)
        sampler.start()
        spawn = multiprocessing.get_context("spawn")  # a pool each: the mix's process lowers its own priority
        with ProcessPoolExecutor(1, spawn) as pool, ProcessPoolExecutor(1, spawn) as newcomer_pool:
            hostile = pool.submit(run_hostile_mix, hostile_priority, ws_url, config.token, mix, windows, frames.shape[1], max_bytes)
            if with_newcomers:
                slots = [(start + to_monotonic, seconds) for start, seconds in newcomer_slots(phases)]
                newcomer_rows = newcomer_pool.submit(run_newcomers, dataclasses.replace(config, url=ws_url), frames, slots)
            run = measure(run_config, frames, pid, start_at, phases)
            run["hostile"] = hostile.result()
            run["newcomers"] = newcomer_figures(newcomer_rows.result()) if with_newcomers else None
        samples = sampler.stop()
    run.pop("_histogram")
    phase_tallies = run.pop("_phase_tallies")
    with_mix, histogram = phase_figures(run, phase_tallies, [p for p in phases if p.name.startswith("mix")], samples, start_at)
    baseline = baseline_histogram = None
    if baseline_s > 0:
        baseline, baseline_histogram = phase_figures(run, phase_tallies, [p for p in phases if p.name.startswith("quiet")],
                                                     samples, start_at)
    result = {**run, **with_mix, "errors": run["errors"]}  # healthy errors: the whole run's, settling included
    server_log = None if url else out_dir / "server.log"
    warmup_s = warmup_fraction * run_config.duration_s
    result.update(mix=mix, hostile_priority=hostile_priority, cycles=cycle_rows(run, phases, samples, start_at), samples=samples,
                  phase_seconds={"quiet": baseline_s / cycles, "mix": config.duration_s / cycles, "settle": settle_seconds(baseline_s / cycles)},
                  mix_windows_s=[(round(p.start - start_at, 3), round(p.end - start_at, 3)) for p in phases if p.name.startswith("mix")],
                  warmup_s=warmup_s, rss_growth=rss_growth(samples, warmup_s),
                  ready_fraction=sum(s["ready"] for s in samples) / max(1, len(samples)),
                  internal_errors=internal_errors(result, server_log),
                  errors_by_code=errors_by_code(result), baseline=baseline)
    result["goals"] = goals(result, baseline)
    report.write_json(result, out_dir / "chaos.json")
    (out_dir / "chaos.md").write_text(chaos_markdown(result))
    histograms = [("healthy, with the hostile mix", histogram)]
    if baseline:
        histograms.insert(0, ("healthy alone (baseline)", baseline_histogram))
    report.latency_plot(histograms, out_dir / "chaos.png", f"kneecast chaos: {config.sessions} healthy session(s) x "
                                                            f"{config.rate_hz:g} Hz, stride {config.stride}")
    server_plot(samples, result["mix_windows_s"], out_dir / "chaos-server.png")
    return result


def server_limits(http_url: str, token: str | None) -> int:
    """The server's `max_message_bytes`, from the `ready` of a throwaway session (the oversize actor exceeds it)."""
    from kneecast.clients.stream import StreamClient

    async def ask() -> int:
        async with StreamClient(http_url.replace("http", "ws", 1) + "/v1/stream", token=token) as client:
            return (await client.start()).limits.max_message_bytes

    return asyncio.run(ask())


def errors_by_code(result: dict) -> dict:
    """Error codes as the server counted them (kneecast_errors_total) and as each side saw them."""
    counted = {}
    for key, value in result["server_metrics"]["counters"].items():
        if key.startswith("kneecast_errors_total{code="):
            counted[key.split("=", 1)[1].rstrip("}")] = value
    refused = sum(v for k, v in result["server_metrics"]["counters"].items() if k.startswith("kneecast_connections_refused_total"))
    return {"server": counted, "hostile": result["hostile"]["codes"], "healthy": result["errors"],
            "hostile_close_codes": result["hostile"]["closes"], "connections_refused_by_server": refused}


def hostile_scheduling(hostile: dict) -> str:
    """How the mix's process was scheduled, as it reported it."""
    return "under SCHED_IDLE" if hostile["policy"] == IDLE_PRIORITY else f"at nice {hostile['niceness']}"


def chaos_markdown(result: dict) -> str:
    c, lines = result["config"], []
    mix = ", ".join(f"{name} x{count}" for name, count in result["mix"].items() if count)
    cycles, baseline = result["cycles"], result["baseline"]
    seconds = result["phase_seconds"]
    layout = (f"{len(cycles)} cycles of {seconds['quiet']:g} s alone then {seconds['mix']:g} s with the mix; a quiet phase after "
              f"a mix phase is counted from {seconds['settle']:g} s after the mix stopped" if baseline and len(cycles) > 1 else
              f"{seconds['quiet']:g} s alone, then with the mix" if baseline else "no baseline")
    lines += [f"Chaos run: {c['sessions']} healthy session(s) x {c['rate_hz']:g} Hz, stride {c['stride']}, {c['encoding']}, "
              f"{c['duration_s']:g} s of hostile mix: {mix} (its process {hostile_scheduling(result['hostile'])}); on "
              f"{report.cpu_label(result['machine'])}",
              "", f"The healthy sessions ran throughout: {layout}.",
              "", *report.figure_header("run")]
    runs = [("baseline (healthy alone)", result["baseline"])] if result["baseline"] else []
    for name, run in runs + [("with the hostile mix", result)]:
        lines.append(f"| {name} |" + report.row_markdown(run).split("|", 2)[2].rstrip())
    if baseline:
        lines += ["", "Where the healthy latency is: in the server (the message completing the window read -> the forecast "
                      "written, as the server reports it) and outside it (the message in transit and waiting to be read, the "
                      "forecast in transit); each part's percentile on its own.", "",
                  "| part | p50 alone ms | p99 alone ms | p50 with the mix ms | p99 with the mix ms |", "|---|---:|---:|---:|---:|"]
        for part, key in (("end to end", "latency_ms"), ("in the server", "in_server_ms"), ("outside the server", "outside_server_ms")):
            lines.append(f"| {part} | {report.fmt(baseline[key]['p50'])} | {report.fmt(baseline[key]['p99'])} | "
                         f"{report.fmt(result[key]['p50'])} | {report.fmt(result[key]['p99'])} |")
    lines += ["", "| goal | value | limit | met |", "|---|---:|---:|:---:|"]
    for name, goal in result["goals"].items():
        lines.append(f"| {name} | {report.fmt(goal['value'], 4)} | {goal['limit']:g} | {'yes' if goal['met'] else 'NO'} |")
    if baseline and len(cycles) > 1:
        lines += ["", "| cycle | p99 alone ms | p99 with the mix ms | ratio | host steal alone | host steal with the mix |",
                  "|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['cycle']} | {report.fmt(r['quiet_p99_ms'])} | {report.fmt(r['mix_p99_ms'])} | {report.fmt(r['ratio'])} | "
                  f"{report.percent(r['quiet_host_steal'])} | {report.percent(r['mix_host_steal'])} |" for r in cycles]
    errors = result["errors_by_code"]
    hostile = result["hostile"]
    rss = [s["rss_mib"] for s in result["samples"] if "rss_mib" in s]
    fds = [s["open_fds"] for s in result["samples"] if "open_fds" in s]
    lines += ["", f"Hostile side: {report.fmt(hostile['cpu']['cores_used'])} cores of CPU, server {report.fmt(result['server_cpu'] and result['server_cpu']['cores_used'])} "
                  f"cores; {hostile['connections']} connections ({hostile['refused']} refused or timed out; "
                  f"{int(errors['connections_refused_by_server'])} refused by the server's per-address budget); "
                  "close codes " + (", ".join(f"{k}: {v}" for k, v in sorted(errors["hostile_close_codes"].items())) or "none") + ".",
              "", "Errors by code, as the server counted them: " +
              (", ".join(f"`{k}` {int(v)}" for k, v in sorted(errors["server"].items())) or "none") +
              f"; healthy sessions' errors: {errors['healthy'] or 'none'}.",
              *newcomer_lines(result["newcomers"]),
              "", f"Internal errors: {result['internal_errors']}.",
              f"Readiness: {result['ready_fraction']:.1%} of {len(result['samples'])} samples ready."]
    if rss:
        lines.append(f"Server RSS {min(rss):.1f}-{max(rss):.1f} MiB (growth after the {result['warmup_s']:g} s warm-up: "
                     f"{report.fmt(result['rss_growth'] and 100 * result['rss_growth'])} %); open fds {min(fds)}-{max(fds)}.")
    return "\n".join(lines) + "\n"


def newcomer_lines(figures: dict | None) -> list[str]:
    if not figures:
        return []
    first, after = figures["first"], figures["after"]

    def part(p: dict) -> str:
        return (f"{report.percent(p['delivered'])} of their windows forecast ({p['forecasts']} of {p['expected_forecasts']}), "
                f"p99 {', '.join(report.fmt(x) for x in p['p99_ms'])} ms")

    return ["", f"Newcomers: {figures['sessions']} legitimate sessions, one connecting a quarter into each mix phase: in their "
                f"first {figures['first_s']:g} s {part(first)}" + (f"; after that {part(after)}" if after["p99_ms"] else "") +
                f"; errors {figures['errors'] or 'none'}."]


def server_plot(samples: list[dict], mix_windows_s: list[tuple[float, float]], path: Path) -> None:
    """RSS and open fds of the server over the run (without its pid, with --url: its readiness instead),
    the mix's phases shaded, not-ready samples marked in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, rss = plt.subplots(figsize=(12, 4))
    t = [s["t_s"] for s in samples]
    if any("rss_mib" in s for s in samples):
        rss.plot(t, [s.get("rss_mib") for s in samples], label="server RSS, MiB", color="tab:blue")
        fds = rss.twinx()
        fds.plot(t, [s.get("open_fds") for s in samples], label="open fds", color="tab:orange")
        fds.set_ylabel("open file descriptors")
        fds.legend(loc="upper right", fontsize=8)
        rss.set_ylabel("MiB")
    else:
        rss.step(t, [int(s["ready"]) for s in samples], where="post", label="/v2/health/ready answered 200", color="tab:green")
        rss.set_ylim(-0.1, 1.1)
        rss.set_ylabel("ready (1) or not (0)")
    for start, end in mix_windows_s:
        rss.axvspan(start, end, color="grey", alpha=0.15, lw=0)
    not_ready = [s["t_s"] for s in samples if not s["ready"]]
    for x in not_ready:
        rss.axvline(x, color="red", alpha=0.4)
    rss.set_xlabel(f"seconds into the run (grey: the hostile mix; red: not ready, {len(not_ready)} of {len(samples)} samples)")
    rss.grid(True, alpha=0.3)
    rss.legend(loc="upper left", fontsize=8)
    rss.set_title("kneecast chaos: the server over time")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
