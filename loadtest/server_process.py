"""A kneecast server in a subprocess on 127.0.0.1, and the one CPU accounting every figure uses.

The load test and the frame-cost run start their own server so that every figure comes with the
server's CPU use (from /proc of the subprocess) and a known configuration; `--url` targets a
running one instead. The server goes through its command line only (`python -m kneecast serve`).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from kneecast.service.background import free_port

REPO_ROOT = Path(__file__).resolve().parent.parent
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def stat_fields(pid: int) -> list[str] | None:
    """/proc/PID/stat after the ")" that ends the command name (field 3, the state, is index 0); None
    once the process is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return None


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, all its threads and its reaped children, from /proc/PID/stat
    (0 once the process is gone)."""
    fields = stat_fields(pid)
    if fields is None:
        return 0.0
    return sum(int(v) for v in fields[11:15]) / CLOCK_TICKS  # field 14 (utime) is index 11, then stime, cutime, cstime


def machine_cpu_ticks() -> tuple[int, int] | None:
    """(ticks the hypervisor stole, all ticks) of every CPU so far, from /proc/stat; None off Linux.

    Steal is time a virtual CPU wanted to run and the host ran something else: on a shared VM it is
    how much of a run's latency the machine, not the code, is to blame for."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError):
        return None
    return fields[7], sum(fields)


def steal_fraction(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share of all CPU time between two machine_cpu_ticks() readings that the hypervisor stole."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1])


@dataclass
class CpuMeter:
    """CPU use of one process between `start()` and `stop()`, in cores (1.0 = one core busy)."""

    pid: int
    cpu0: float = 0.0
    wall0: float = 0.0

    def start(self) -> None:
        self.cpu0, self.wall0 = cpu_seconds(self.pid), time.perf_counter()

    def stop(self) -> dict:
        cpu, wall = cpu_seconds(self.pid) - self.cpu0, time.perf_counter() - self.wall0
        return {"pid": self.pid, "cpu_seconds": round(cpu, 3), "wall_seconds": round(wall, 3),
                "cores_used": round(cpu / wall, 3) if wall > 0 else None, "cores_available": os.cpu_count()}


class ServerProcess:
    """`kneecast serve` on 127.0.0.1:free-port (or `port`, e.g. to restart a server where it was), ready
    (health/ready is 200) when entered.

    `extra_args` go to `kneecast serve` as they are; `env` adds environment variables (the
    service's settings object reads KNEECAST_* variables).
    """

    def __init__(self, extra_args: list[str] | None = None, env: dict[str, str] | None = None,
                 ready_timeout_s: float = 120.0, log_path: Path | None = None, port: int | None = None):
        self.port = port or free_port()
        self.extra_args = extra_args or []
        self.env = {**os.environ, **(env or {})}
        self.ready_timeout_s = ready_timeout_s
        self.log_path = log_path
        self.process: subprocess.Popen | None = None

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"

    @property
    def pid(self) -> int:
        assert self.process is not None
        return self.process.pid

    def __enter__(self) -> "ServerProcess":
        command = [sys.executable, "-m", "kneecast", "serve", "--host", "127.0.0.1", "--port", str(self.port),
                   *self.extra_args]
        log = open(self.log_path, "wb") if self.log_path else subprocess.DEVNULL
        self.process = subprocess.Popen(command, cwd=REPO_ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with code {self.process.returncode} before it was ready"
                                   f" (command: {' '.join(command)}; log: {self.log_path or 'not kept'})")
            try:
                if httpx.get(f"{self.http_url}/v2/health/ready", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.__exit__()
        raise RuntimeError(f"server not ready after {self.ready_timeout_s:.0f} s (command: {' '.join(command)})")

    def __exit__(self, *exc_info) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
