"""Shutdown and crash semantics on real `kneecast serve` processes (docs/PROTOCOL.md 1.8, docs/deploy.md).

- SIGTERM under load: 4 sessions on the real-time clock; every window whose frames were sent before
  the signal is forecast, every session ends with `shutting_down` and close code 1001, the process
  exits 0 (or by the re-raised SIGTERM) within the grace period.
- kill -9 and restart on the same port: the reconnecting client backs off until the new server is
  up, replays its last window and gets its next forecast at once, on the old stride phase, without
  `warming`.
Plus the pure parts of the reconnecting client: its frame history and its backoff.
"""

from __future__ import annotations

import asyncio
import os
import signal
import time

import numpy as np
import pytest

from kneecast.clients.stream import Backoff, FrameHistory, KneecastError, Prediction, StreamClient
from kneecast.loadtest.load_generator import LoadConfig, frame_data
from kneecast.loadtest.replicas import realtime_sessions
from kneecast.loadtest.server_process import ServerProcess
from tests.common import MODELS, require_models

GRACE_S = 5.0


@pytest.fixture(scope="module")
def server_args() -> list[str]:
    require_models()
    return ["--model-repository", str(MODELS), "--warmup-runs", "1", "--shutdown-grace-s", str(GRACE_S)]


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.ascontiguousarray(frame_data(40, seconds=3.0)[:3000], dtype=np.float32)


class SessionUnderSignal:
    """One session on the real-time clock (10 frames every 10 ms, stride 10: a window per message)
    that sends a window only once the previous one is forecast, so that the freshest-window policy
    never replaces one: every window due before the signal must then be forecast, none excused.
    `next_seq` is the first frame not yet sent: the test reads it the moment it signals the server,
    wherever the session is then (waiting, sleeping, or sending: a frame counts once its send returned)."""

    def __init__(self, url: str, frames: np.ndarray):
        self.client = StreamClient(url)
        self.frames = frames
        self.forecast: set[int] = set()
        self.stale = 0
        self.codes: list[str] = []
        self.next_seq = 0
        self.sent_before_signal = 0
        self.seq_len = 0
        self.answered = asyncio.Event()
        self.ended = False

    async def run(self) -> None:
        await self.client.connect()
        self.seq_len = (await self.client.start(encoding="binary", stride=10)).seq_len
        receiving = asyncio.create_task(self.receive())
        t0 = time.perf_counter()
        for k in range(10_000):
            self.next_seq = 10 * k
            sent = 10 * k - 1  # the last frame sent so far; the last window it completed ends at:
            last_window = sent - (sent - (self.seq_len - 1)) % 10
            while last_window >= self.seq_len - 1 and last_window not in self.forecast and not self.ended:
                self.answered.clear()
                await self.answered.wait()
            if self.ended:
                break
            delay = t0 + 0.01 * k - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            try:
                await self.client.send_frames(self.frames[(10 * k) % 2990:][:10], seq=10 * k)
            except KneecastError as error:
                self.codes.append(f"send: {error.code}")
                break
        await asyncio.wait_for(receiving, 10)

    async def receive(self) -> None:
        try:
            while True:
                try:
                    message = await self.client.recv()
                except StopAsyncIteration:
                    return
                except KneecastError as error:
                    self.codes.append(error.code)
                    if error.code == "connection_closed":
                        return
                    continue
                if isinstance(message, Prediction):
                    self.forecast.add(message.seq)
                    self.stale += message.stale_replaced
                    self.answered.set()
        finally:
            self.ended = True
            self.answered.set()

    def due_before_signal(self) -> set[int]:
        return set(range(self.seq_len - 1, self.sent_before_signal, 10))


def test_sigterm_under_load_delivers_in_flight_forecasts_and_closes_1001(server_args, frames):
    with ServerProcess(server_args) as server:
        sessions = [SessionUnderSignal(server.ws_url, frames) for _ in range(4)]

        async def main() -> float:
            running = [asyncio.create_task(s.run()) for s in sessions]
            await asyncio.sleep(2.0)
            os.kill(server.pid, signal.SIGTERM)
            for s in sessions:  # no await since the kill: no session has moved on
                s.sent_before_signal = s.next_seq
            signalled_at = time.perf_counter()
            await asyncio.gather(*running)
            return signalled_at

        signalled_at = asyncio.run(main())
        server.process.wait(timeout=GRACE_S + 10)
        exited_after = time.perf_counter() - signalled_at
        # uvicorn re-raises the SIGTERM it handled once the graceful stop is done (shell status 143)
        assert server.process.returncode in (0, -signal.SIGTERM)
    assert exited_after < GRACE_S
    for s in sessions:
        due = s.due_before_signal()
        assert len(due) >= 10  # (about 185 in 2 s when the machine keeps up: no speed is asserted)
        assert due <= s.forecast, f"windows due before SIGTERM and not forecast: {sorted(due - s.forecast)[:10]}"
        assert s.stale == 0
        assert s.codes in (["shutting_down"], ["shutting_down", "send: connection_closed"])
        assert s.client.ws.close_code == 1001
    # print, not assert: the figure PROTOCOL.md / deploy.md quote
    print(f"SIGTERM: {sum(len(s.due_before_signal()) for s in sessions)} windows due before the signal, "
          f"{sum(len(s.due_before_signal() & s.forecast) for s in sessions)} forecast, exit after {exited_after:.2f} s")


def test_kill_9_and_restart_the_client_reconnects_and_resumes_without_warming(server_args, tmp_path):
    config = LoadConfig(url="", sessions=2, duration_s=20.0, drain_s=3.0)
    frames = frame_data(40)
    first = ServerProcess(server_args, log_path=tmp_path / "first.log").__enter__()
    port = first.port
    restarted: list[ServerProcess] = []

    async def crash_and_restart(t0: float) -> float:
        await asyncio.sleep(max(0.0, t0 + 1.5 - time.perf_counter()))
        first.process.kill()
        first.process.wait()
        second = await asyncio.to_thread(ServerProcess(server_args, log_path=tmp_path / "second.log", port=port).__enter__)
        restarted.append(second)
        return time.perf_counter()

    try:
        logs, ready_again_at = asyncio.run(realtime_sessions(f"ws://127.0.0.1:{port}/v1/stream", config, frames, crash_and_restart))
    finally:
        first.__exit__()
        for server in restarted:
            server.__exit__()
    assert restarted, "the second server did not start"
    for log in logs:
        assert len(log.reconnects) == 1, log.reconnects
        reconnect = log.reconnects[0]
        assert reconnect["attempts"] > 1 and reconnect["replayed_frames"] >= 128  # it waited for the restart
        assert reconnect["resumed_at"] is not None, "no forecast after the reconnect"
        # the next try after the server is up comes within the backoff's longest delay
        assert reconnect["resumed_at"] - ready_again_at <= Backoff().max_s + 1.0
        assert (reconnect["first_seq"] - 127) % 10 == 0  # on the old session's stride phase
        assert log.warming_after_reconnect == 0  # the replayed window filled the new session's buffer
        assert not log.errors
        after = {seq for seq in log.due if seq >= reconnect["first_seq"]}
        assert len(after - log.forecast) <= log.stale_replaced  # nothing lost once resumed
        print(f"kill -9: reconnected after {reconnect['attempts']} attempts, {reconnect['down_s']:.2f} s down; next forecast "
              f"{reconnect['resumed_at'] - ready_again_at:.3f} s after the new server was ready")


def test_frame_history_holds_short_gaps_restarts_on_long_ones_and_keeps_the_last_frames():
    history = FrameHistory(keep=5, max_gap_frames=3)
    frame = lambda v, n=1: np.full((n, 2), v, dtype=np.float32)  # noqa: E731
    history.add(0, frame(0, 3))
    history.add(3, frame(3, 2))
    assert (history.first_seq, history.next_seq) == (0, 5)
    history.add(7, frame(7))  # a gap of 2 is held: frames 5 and 6 repeat frame 4's values
    assert (history.first_seq, history.next_seq) == (3, 8)
    np.testing.assert_array_equal(history.since(5)[:, 0], [3, 3, 7])
    history.add(6, frame(6, 3))  # seqs 6, 7 are late; only seq 8 is new
    assert history.next_seq == 9 and history.since(8)[0, 0] == 6
    history.add(20, frame(20, 7))  # a gap of 11 > 3: the history restarts, keeping the last 5
    assert (history.first_seq, history.next_seq) == (22, 27)


def test_backoff_tries_at_once_then_doubles_with_jitter_up_to_its_cap():
    delays = Backoff(initial_s=0.1, max_s=0.4).delays()
    first, *rest = [next(delays) for _ in range(6)]
    assert first == 0.0
    caps = [0.1, 0.2, 0.4, 0.4, 0.4]
    assert all(cap / 2 <= d <= cap for d, cap in zip(rest, caps))
