"""`kneecast loadtest --replicas N`: N `kneecast serve` replicas behind HAProxy on this machine, real-time
sessions on the reconnecting client spread over them, one replica killed with SIGKILL mid-run.

What it measures (docs/deploy.md): how the balancer spread the sessions (each replica's
`kneecast_active_sessions`), that the sessions of the surviving replicas lose no forecast and never
reconnect, and how long after the kill the killed replica's clients get their next forecast
through the balancer from another replica (the issue's goal: within 1 s).

The sessions here use `clients.stream.ReconnectingStream`, which is what is under test: on the kill
it reconnects through the balancer and replays its last window, so the new replica's first
forecast needs no warm-up. Latency is timed as `load_generator` times it, from the scheduled send.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import dataclasses
import shutil
import subprocess
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from kneecast.clients.stream import KneecastError, Prediction, ReconnectingStream, Reconnected, drain, read_messages
from kneecast.loadtest import report
from kneecast.loadtest.load_generator import HIST_MIN_US, LoadConfig, new_histogram, summarise
from kneecast.loadtest.server_process import REPO_ROOT, ServerProcess
from kneecast.loadtest.stream_load import stream_frames
from kneecast.service.background import free_port

HAPROXY_CONFIG = REPO_ROOT / "deploy" / "haproxy" / "haproxy.cfg"
MAX_RESUME_S = 1.0  # the goal for the killed replica's clients


# --- one real-time session on the reconnecting client -------------------------------------------------------


@dataclasses.dataclass
class SessionLog:
    """One session's view: which windows were due and which were forecast, and its reconnects."""

    due: set = dataclasses.field(default_factory=set)  # seqs of the windows its frames completed
    forecast: set = dataclasses.field(default_factory=set)
    stale_replaced: int = 0
    warming_after_reconnect: int = 0
    errors: Counter = dataclasses.field(default_factory=Counter)
    reconnects: list = dataclasses.field(default_factory=list)  # {"noticed_at", "resumed_at", "down_s", "attempts", ...}
    latency: object = dataclasses.field(default_factory=new_histogram)

    @property
    def lost(self) -> int:
        """Windows neither forecast nor reported replaced by the freshest-window policy."""
        return len(self.due - self.forecast) - self.stale_replaced


async def realtime_session(url: str, config: LoadConfig, frames: np.ndarray, t0: float) -> SessionLog:
    """Send `config.chunk` frames every period on the schedule from `t0`, read concurrently; the
    client reconnects by itself. Ends after the last message and `config.drain_s`."""
    log = SessionLog()
    stream = ReconnectingStream(url, token=config.token, encoding=config.encoding, stride=config.stride,
                                horizons_ms=list(config.horizons_ms) if config.horizons_ms else None)
    ready = await stream.start()
    n_messages = config.messages_per_session
    last_seq = n_messages * config.chunk - 1
    log.due = set(range(ready.seq_len - 1, last_seq + 1, config.stride))
    starts = t0 + np.arange(n_messages) * config.period_s
    n_slots = len(frames) // config.chunk

    async def sender() -> None:
        for k in range(n_messages):
            delay = starts[k] - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            starts[k] = min(starts[k], time.perf_counter())
            slot = k % n_slots
            await stream.send_frames(frames[slot * config.chunk:(slot + 1) * config.chunk], seq=k * config.chunk)

    pending: dict | None = None  # the reconnect waiting for its first forecast

    def on_message(message) -> bool:
        nonlocal pending
        if isinstance(message, Reconnected):
            pending = {"noticed_at": time.perf_counter() - message.down_s, "down_s": message.down_s,
                       "attempts": message.attempts, "replayed_frames": message.replayed_frames,
                       "cause": message.error, "resumed_at": None, "first_seq": None}
            log.reconnects.append(pending)
        elif isinstance(message, Prediction):
            log.forecast.add(message.seq)
            log.stale_replaced += message.stale_replaced
            log.latency.record_value(max(HIST_MIN_US, int((message.received_at - starts[message.seq // config.chunk]) * 1e6)))
            if pending is not None:
                pending.update(resumed_at=message.received_at, first_seq=message.seq)
                pending = None
            return message.seq + config.stride > last_seq
        elif pending is not None and message.type == "warming":
            log.warming_after_reconnect += 1
        return False

    def on_error(error: KneecastError) -> None:
        log.errors[error.code] += 1

    receiving = asyncio.create_task(read_messages(stream, on_message, on_error, ends_on=("reconnect_failed",)))
    await sender()
    await drain(receiving, config.drain_s)
    await stream.close()
    return log


async def realtime_sessions(url: str, config: LoadConfig, frames: np.ndarray, during=None) -> tuple[list[SessionLog], object]:
    """`config.sessions` real-time sessions, staggered over a period as in `load_generator`; `during(t0)`,
    when given, runs beside them (e.g. the kill). Returns the logs and what `during` returned."""
    t0 = time.perf_counter() + 0.5 + 0.02 * config.sessions  # every session connected before the clock starts
    offsets = [t0 + i * config.period_s / config.sessions for i in range(config.sessions)]
    jobs = [realtime_session(url, config, frames, start) for start in offsets]
    side = asyncio.create_task(during(t0)) if during else None
    logs = await asyncio.wait_for(asyncio.gather(*jobs), config.duration_s + config.drain_s + 60)
    return logs, (await side if side else None)


# --- HAProxy -----------------------------------------------------------------------------------------------


def haproxy_config(template: str, frontend_port: int, backend_ports: list[int]) -> str:
    """deploy/haproxy/haproxy.cfg with its `bind` on `frontend_port` and one `server` line per backend."""
    lines, servers_written = [], False
    for line in template.splitlines():
        stripped = line.strip()
        if stripped.startswith("bind "):
            line = f"    bind 127.0.0.1:{frontend_port}"
        elif stripped.startswith("server "):
            if servers_written:
                continue
            line = "\n".join(f"    server replica{i + 1} 127.0.0.1:{port} check" for i, port in enumerate(backend_ports))
            servers_written = True
        lines.append(line)
    if not servers_written:
        raise ValueError(f"{HAPROXY_CONFIG}: no `server` line to replace")
    return "\n".join(lines) + "\n"


def haproxy_missing() -> str | None:
    """Why HAProxy cannot run here, or None."""
    if shutil.which("haproxy") is None:
        return "haproxy is not installed (`make system-packages` installs the Debian package; it needs root and apt-get)"
    return None


@contextlib.contextmanager
def haproxy(backend_ports: list[int], out_dir: Path, ready_timeout_s: float = 20.0):
    """HAProxy in the foreground on a free port in front of `backend_ports`; yields its port once a
    request through it reaches a ready replica."""
    if (why := haproxy_missing()) is not None:
        raise RuntimeError(why)
    port = free_port()
    config = out_dir / "haproxy.cfg"
    config.write_text(haproxy_config(HAPROXY_CONFIG.read_text(), port, backend_ports))
    check = subprocess.run(["haproxy", "-c", "-f", str(config)], capture_output=True, text=True)
    if check.returncode != 0:
        raise RuntimeError(f"{config}: haproxy refuses the configuration:\n{check.stdout}{check.stderr}")
    with open(out_dir / "haproxy.log", "wb") as log:
        process = subprocess.Popen(["haproxy", "-db", "-f", str(config)], stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + ready_timeout_s
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"haproxy exited with code {process.returncode}; see {out_dir / 'haproxy.log'}")
            try:
                if httpx.get(f"http://127.0.0.1:{port}/v2/health/ready", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"nothing ready behind haproxy on port {port} after {ready_timeout_s:g} s")
            time.sleep(0.1)
        yield port
    finally:
        process.terminate()
        process.wait(timeout=10)


@contextlib.contextmanager
def replica_processes(n: int, server_args: list[str], out_dir: Path):
    """N `kneecast serve` replicas, started at the same time (each loads and warms its model)."""
    # the balancer keeps the per-client connection budget (deploy/haproxy/haproxy.cfg): here every client is HAProxy
    replica_args = ["--max-connection-rate", "0", *server_args]
    servers = [ServerProcess(replica_args, log_path=out_dir / f"replica{i + 1}.log") for i in range(n)]
    with contextlib.ExitStack() as stack:
        with concurrent.futures.ThreadPoolExecutor(n) as pool:
            started = [pool.submit(server.__enter__) for server in servers]
            for server, future in zip(servers, started):
                stack.callback(server.__exit__)
            for future in started:
                future.result()
        yield servers


def active_sessions(http_url: str) -> int | None:
    """The replica's `kneecast_active_sessions`, summed over models; None when it does not answer."""
    try:
        text = httpx.get(f"{http_url}/metrics", timeout=2.0).text
    except httpx.HTTPError:
        return None
    return int(sum(sample.value for family in text_string_to_metric_families(text)
                   if family.name == "kneecast_active_sessions" for sample in family.samples))


# --- the run -----------------------------------------------------------------------------------------------


def replicas(config: LoadConfig, n_replicas: int, out_dir: Path, server_args: list[str], kill_at_s: float | None = None) -> dict:
    """The multi-replica run; replicas.json/.md/.png in `out_dir`."""
    if n_replicas < 2:
        raise ValueError("--replicas needs at least 2 replicas: one is killed and the others must take its clients")
    kill_at_s = config.duration_s / 2 if kill_at_s is None else kill_at_s
    if not 0 < kill_at_s < config.duration_s:
        raise ValueError(f"--kill-at {kill_at_s:g} must fall inside the run's {config.duration_s:g} s")
    out_dir.mkdir(parents=True, exist_ok=True)
    with replica_processes(n_replicas, server_args, out_dir) as servers, \
            haproxy([s.port for s in servers], out_dir) as port:  # fmt: skip
        url = f"ws://127.0.0.1:{port}/v1/stream"
        config = dataclasses.replace(config, url=url)
        frames = stream_frames(url, config.token)
        kill = {}

        async def kill_one(t0: float) -> None:
            await asyncio.sleep(max(0.0, t0 + 0.3 - time.perf_counter()))
            kill["spread"] = [active_sessions(s.http_url) for s in servers]
            await asyncio.sleep(max(0.0, t0 + kill_at_s - time.perf_counter()))
            victim = int(np.argmax(kill["spread"]))
            servers[victim].process.kill()  # SIGKILL: no drain, no close frames
            kill.update(replica=victim + 1, at=time.perf_counter(), at_s=kill_at_s)
            servers[victim].process.wait()
            await asyncio.sleep(1.5)
            kill["spread_after"] = [active_sessions(s.http_url) for s in servers]

        logs, _ = asyncio.run(realtime_sessions(url, config, frames, kill_one))
    result = summarise_replicas(config, n_replicas, logs, kill)
    write_replicas(result, logs, out_dir)
    return result


def summarise_replicas(config: LoadConfig, n_replicas: int, logs: list[SessionLog], kill: dict) -> dict:
    moved = [log for log in logs if log.reconnects]
    stayed = [log for log in logs if not log.reconnects]
    resumes = [r["resumed_at"] - kill["at"] if r["resumed_at"] else None for log in moved for r in log.reconnects]

    def group(members: list[SessionLog]) -> dict:
        histogram = new_histogram()
        for log in members:
            histogram.add(log.latency)
        return {"sessions": len(members), "due": sum(len(log.due) for log in members),
                "forecast": sum(len(log.forecast) for log in members),
                "stale_replaced": sum(log.stale_replaced for log in members), "lost": sum(log.lost for log in members),
                "errors": dict(sum((log.errors for log in members), Counter())), "latency_ms": summarise(histogram)}

    return {
        "config": {k: v for k, v in dataclasses.asdict(config).items() if k != "token"}, "replicas": n_replicas,
        "machine": report.machine(),
        "killed_replica": kill.get("replica"), "kill_at_s": kill.get("at_s"),
        "sessions_per_replica_before": kill.get("spread"), "sessions_per_replica_after": kill.get("spread_after"),
        "survivors": group(stayed), "moved": group(moved),
        "moved_resume_s": resumes,
        "moved_max_resume_s": max((r for r in resumes if r is not None), default=None) if all(r is not None for r in resumes) else None,
        "moved_reconnects": [{k: v for k, v in r.items() if k not in ("noticed_at", "resumed_at")} for log in moved for r in log.reconnects],
        "moved_warming_after_reconnect": sum(log.warming_after_reconnect for log in moved),
    }


def write_replicas(result: dict, logs: list[SessionLog], out_dir: Path) -> None:
    report.write_json(result, out_dir / "replicas.json")
    (out_dir / "replicas.md").write_text(replicas_markdown(result))
    groups = [("surviving replicas' sessions", [log for log in logs if not log.reconnects]),
              ("killed replica's sessions (reconnected)", [log for log in logs if log.reconnects])]
    histograms = []
    for label, members in groups:
        histogram = new_histogram()
        for log in members:
            histogram.add(log.latency)
        histograms.append((label, histogram))
    c = result["config"]
    report.latency_plot(histograms, out_dir / "replicas.png",
                        f"kneecast: {result['replicas']} replicas behind HAProxy, {c['sessions']} sessions, replica "
                        f"{result['killed_replica']} killed at {result['kill_at_s']:g} s")


def replicas_markdown(result: dict) -> str:
    c = result["config"]
    lines = [f"Replicas: {c['sessions']} real-time session(s) x {c['rate_hz']:g} Hz, stride {c['stride']}, {c['encoding']}, "
             f"{c['duration_s']:g} s through HAProxy (leastconn) to {result['replicas']} replicas; replica "
             f"{result['killed_replica']} killed (SIGKILL) at {result['kill_at_s']:g} s; on {report.cpu_label(result['machine'])}", "",
             f"Sessions per replica before the kill: {result['sessions_per_replica_before']}; 1.5 s after it: "
             f"{result['sessions_per_replica_after']}.", "",
             "| sessions | count | windows due | forecast | stale replaced | lost | errors | p50 ms | p99 ms | max ms |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, key in (("on the surviving replicas", "survivors"), ("on the killed replica", "moved")):
        g = result[key]
        lat = g["latency_ms"]
        lines.append(f"| {name} | {g['sessions']} | {g['due']} | {g['forecast']} | {g['stale_replaced']} | {g['lost']} | "
                     f"{sum(g['errors'].values())} | {report.fmt(lat['p50'])} | {report.fmt(lat['p99'])} | {report.fmt(lat['max'])} |")
    resumes = ", ".join(report.fmt(r, 3) for r in result["moved_resume_s"]) or "none"
    lines += ["", f"Killed replica's clients: next forecast {resumes} s after the kill (max "
                  f"{report.fmt(result['moved_max_resume_s'], 3)} s; goal <= {MAX_RESUME_S:g} s); `warming` after "
                  f"reconnecting: {result['moved_warming_after_reconnect']}. Goals met: {'yes' if replicas_ok(result) else 'NO'}."]
    return "\n".join(lines) + "\n"


def replicas_ok(result: dict) -> bool:
    """The issue's goals: nothing lost on the other replicas, the killed replica's clients back within 1 s."""
    return bool(result["moved"]["sessions"] and result["survivors"]["lost"] == 0 and result["survivors"]["sessions"]
                and result["moved_max_resume_s"] is not None and result["moved_max_resume_s"] <= MAX_RESUME_S)
