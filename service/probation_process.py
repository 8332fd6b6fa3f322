"""New sessions' inference in a child process under SCHED_IDLE: on CPU time the running controllers leave.

While established sessions stream, a model's engine hands the windows of sessions on probation
(service.slots: their first `probation_s`) to a thread of its own, the probation lane, which sends each
batch over a socket to this child and waits for its forecasts. The child has its own interpreter and its
own runtime session, so it shares no GIL and no lock with the server, and it runs under Linux's
SCHED_IDLE policy: the kernel gives it a core only when no other thread wants one, and takes the core
back the moment one does. A reconnect loop or a flood of sessions then costs the running controllers
next to nothing. (A thread under SCHED_IDLE inside the server was measured too, and was worse: preempted
while it holds the GIL or a lock, it stalls the event loop and the workers; docs/deploy.md.)

The child is `python -m kneecast.service.probation_process FD OPENING`: the server's interpreter, one
end of a socket pair, and how to open the model. It ends when the server closes its end, after the
engine's drain; it ignores SIGINT and SIGTERM, which a terminal or `kill` of the process group sends it
along with the server. A server killed outright closes its end too.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .settings import ModelServing

READY = "ready"
STOP_S = 5.0  # a child that has not exited this long after its socket closed is killed


class ProbationProcessGone(RuntimeError):
    """The child did not start, exited, or its socket broke: the engine's own workers take its windows."""


def lower_priority() -> str:
    """Put this process under SCHED_IDLE (no privilege needed to lower one's own policy); where the
    kernel has none, nice 19. Returns the policy it got, for the log."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    except (AttributeError, OSError):
        os.nice(19 - os.nice(0))
        return "nice 19"


def open_single_thread(runtime: str, variant: str, path: str, graph_optimization: str, spinning: bool):
    """The backend of an ONNX file the server already verified and opened, opened again on one thread.
    onnxruntime's imports alone: the server's modules (pydantic among them) stay out of the child."""
    if runtime == "openvino":
        from .backends import OpenVINOBackend

        return OpenVINOBackend(path, variant, threads=1, workers=1)
    import onnxruntime as ort

    from .onnx_session import OnnxRuntimeBackend, session_options

    options = session_options(1, 1, graph_optimization, spinning)
    return OnnxRuntimeBackend(ort.InferenceSession(path, sess_options=options, providers=["CPUExecutionProvider"]))


def serve_windows(opening: dict, conn) -> None:
    """The child: open the model (open_single_thread's arguments), say READY (or why not), then answer
    each batch of windows with (True, forecasts) or (False, the runtime's error) until the socket closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        policy = lower_priority()
        backend = open_single_thread(**opening)
    except Exception as error:  # anything that stops the start is reported to the server, which serves without us
        conn.send(f"{type(error).__name__}: {error}")
        return
    conn.send((READY, policy))
    try:
        while True:
            windows = conn.recv()
            try:
                conn.send((True, backend.run(windows)))
            except Exception as error:  # the runtime's error types vary; the callers get inference_failed, as in the server
                conn.send((False, f"{type(error).__name__}: {error}"))
    except (EOFError, OSError):  # the server closed the socket, or is gone
        return


def main() -> None:
    """The child's entry point: `python -m kneecast.service.probation_process FD OPENING` (OPENING: JSON)."""
    serve_windows(json.loads(sys.argv[2]), Connection(int(sys.argv[1])))


class ProbationProcess:
    """The server's side of one child: start it, send it batches, stop it. One thread (the engine's
    probation lane) calls `run`."""

    def __init__(self, serving: ModelServing, path: Path):
        opening = dict(runtime=serving.runtime, variant=serving.variant, path=str(path), graph_optimization=serving.graph_optimization,
                       spinning=serving.spinning)  # fmt: skip
        ours, theirs = socket.socketpair()
        with theirs:  # a new interpreter, not a fork: never fork a process that runs threads
            self.process = subprocess.Popen([sys.executable, "-m", __name__, str(theirs.fileno()), json.dumps(opening)],
                                            pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL)  # fmt: skip
        self.conn = Connection(ours.detach())
        self.policy: str | None = None

    @property
    def pid(self) -> int | None:
        return self.process.pid

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the child has opened the model; ProbationProcessGone says why it did not."""
        try:
            if not self.conn.poll(timeout_s):
                raise ProbationProcessGone(f"the probation process did not open the model within {timeout_s:g} s")
            message = self.conn.recv()
        except (EOFError, OSError):
            raise ProbationProcessGone(f"the probation process exited while starting (exit code {self.exit_code()})") from None
        if not isinstance(message, tuple) or message[0] != READY:
            raise ProbationProcessGone(f"the probation process could not open the model: {message}")
        self.policy = message[1]

    def run(self, windows: np.ndarray) -> np.ndarray:
        """Forecasts of a batch, computed in the child; RuntimeError with the child's message when its
        runtime failed, ProbationProcessGone when the child is gone."""
        try:
            self.conn.send(windows)
            ok, value = self.conn.recv()
        except (EOFError, OSError):
            raise ProbationProcessGone(f"the probation process exited (exit code {self.exit_code()})") from None
        if not ok:
            raise RuntimeError(value)
        return value

    def exit_code(self) -> int | None:
        """The child's exit status (negative: the signal that ended it), once it has exited."""
        try:
            return self.process.wait(STOP_S)
        except subprocess.TimeoutExpired:
            return None

    def close(self) -> None:
        """Close the socket, which ends the child; kill it if it has not exited within STOP_S."""
        self.conn.close()
        if self.exit_code() is None:
            self.process.kill()
            self.process.wait()


if __name__ == "__main__":
    main()
