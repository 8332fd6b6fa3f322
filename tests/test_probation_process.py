"""The probation process (service.probation_process): new sessions' windows computed in a child under
SCHED_IDLE while established sessions stream; a child that cannot start or dies leaves its part to the
engine's workers, and losing it loses no window. On the real bundled model and real child processes.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from kneecast.loadtest.server_process import ServerProcess, process_tree, running
from kneecast.service.engine import ESTABLISHED_STREAMING_S, InferenceEngine
from kneecast.service.metrics import Metrics
from kneecast.service.probation_process import ProbationProcess, ProbationProcessGone
from kneecast.service.repository import ModelRepository
from kneecast.service.settings import Settings, resolve_serving

REPO = Path(__file__).resolve().parent.parent
MODELS = Path(os.environ.get("KNEECAST_TEST_MODELS", REPO / "models"))


@pytest.fixture(scope="module")
def model():
    if not (MODELS / "focalgatednet").is_dir():
        pytest.skip(f"no model repository at {MODELS} (set KNEECAST_TEST_MODELS)")
    return ModelRepository(MODELS).load("focalgatednet")


@contextlib.contextmanager
def started(model, workers: int = 2) -> Iterator[tuple[InferenceEngine, Metrics]]:
    """An engine with a probation process, started, and stopped (which ends the child) on the way out."""
    metrics = Metrics()
    serving = resolve_serving(Settings(), model.manifest.serving)
    engine = InferenceEngine(model, metrics.for_model(model.name, model.version, model.variant), max_batch=1, max_queue_delay_s=0,
                             workers=workers, probation_serving=serving)  # fmt: skip
    engine.start()
    try:
        yield engine, metrics
    finally:
        engine.stop()


@contextlib.contextmanager
def paused(process: ProbationProcess) -> Iterator[None]:
    """The child stopped (SIGSTOP): what it holds waits, what it would take stays queued."""
    os.kill(process.pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(process.pid, signal.SIGCONT)


def process_up(metrics: Metrics) -> float:
    return metrics.registry.get_sample_value("kneecast_probation_process_up", {"model": "focalgatednet", "version": "1"})


def window(model, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((1, model.seq_len, model.n_channels)).astype(np.float32)


async def forecast(engine: InferenceEngine, windows: np.ndarray, probation: bool, timeout_s: float = 10.0) -> np.ndarray:
    item = engine.submit(windows, probation=probation)
    return (await asyncio.wait_for(item.future, timeout_s)).outputs


def test_newcomers_windows_run_in_the_probation_process_under_sched_idle_while_established_sessions_stream(model):
    """The child computes the newcomers' windows, and only they wait for it: with the child stopped
    (SIGSTOP), an established session's windows are still forecast and a newcomer's waits until the
    child runs again. With nobody established (a cold start) the workers take newcomers' windows too."""
    with started(model) as (engine, metrics):
        child = engine.probation_process
        assert child is not None and process_up(metrics) == 1
        if hasattr(os, "SCHED_IDLE"):
            assert os.sched_getscheduler(child.pid) == os.SCHED_IDLE and child.policy == "SCHED_IDLE"
        newcomer_window = window(model, 1)

        async def main():
            cold = await forecast(engine, newcomer_window, probation=True)  # nobody established: any thread
            with paused(child):
                await forecast(engine, window(model, 2), probation=False)  # an established session streams
                waiting = engine.submit(newcomer_window, probation=True)
                await asyncio.sleep(0.1)
                queued = engine.submit(window(model, 4), probation=True)
                for _ in range(3):
                    await forecast(engine, window(model, 3), probation=False)
                    await asyncio.sleep(0.1)
                assert not waiting.future.done() and waiting.taken  # taken by the lane, computing in the stopped child
                assert not queued.taken  # no worker takes a newcomer's window meanwhile
            isolated = (await asyncio.wait_for(waiting.future, 10)).outputs
            await asyncio.wait_for(queued.future, 10)
            np.testing.assert_allclose(isolated, cold, atol=1e-4)
            np.testing.assert_allclose(isolated, model.session.run(None, {model.input_name: newcomer_window})[0], atol=1e-4)

        asyncio.run(main())
    assert child.process.returncode == 0  # it ended when the engine closed its socket
    assert process_up(metrics) == 0


def test_a_probation_process_killed_hands_its_windows_to_the_workers_and_loses_none(model):
    with started(model) as (engine, metrics):
        child = engine.probation_process

        async def main():
            await forecast(engine, window(model, 1), probation=False)  # an established session streams
            os.kill(child.pid, signal.SIGKILL)
            child.process.wait(5)
            assert (await forecast(engine, window(model, 2), probation=True)).shape == (1, model.pred_len)  # the lane ran it here
            assert process_up(metrics) == 0
            for seed in range(3, 6):  # the workers take newcomers' windows from now on, beside the established
                await forecast(engine, window(model, seed), probation=False)
                assert (await forecast(engine, window(model, seed), probation=True)).shape == (1, model.pred_len)

        asyncio.run(main())
    assert not engine._lane.is_alive()


def test_a_probation_process_that_cannot_open_its_model_says_why_and_the_workers_serve(model, tmp_path):
    broken = tmp_path / "model.onnx"
    broken.write_bytes(b"not an onnx graph")
    serving = resolve_serving(Settings(), model.manifest.serving)
    process = ProbationProcess(serving, broken)
    with pytest.raises(ProbationProcessGone, match="could not open the model: .*(protobuf|INVALID|Load model)"):
        process.wait_ready(60)
    process.close()
    assert process.process.returncode == 0

    with started(dataclasses.replace(model, path=broken)) as (engine, metrics):  # the file the child opens; the server's session is fine
        assert engine.probation_process is None and process_up(metrics) == 0

        async def main():
            await forecast(engine, window(model, 1), probation=False)
            assert (await forecast(engine, window(model, 2), probation=True)).shape == (1, model.pred_len)

        asyncio.run(main())


def test_with_nobody_established_the_workers_serve_newcomers_and_the_lane_waits(model):
    """A cold start (no established window for ESTABLISHED_STREAMING_S): newcomers' windows are the
    workers', as any window, even with the child stopped; once an established session streams again,
    the next one is the lane's."""
    with started(model) as (engine, _):
        child = engine.probation_process

        async def main():
            with paused(child):
                await forecast(engine, window(model, 1), probation=False)
                await asyncio.sleep(ESTABLISHED_STREAMING_S + 0.2)
                for seed in (2, 3):
                    assert (await forecast(engine, window(model, seed), probation=True, timeout_s=5)).shape == (1, model.pred_len)
                await forecast(engine, window(model, 4), probation=False)
                waiting = engine.submit(window(model, 5), probation=True)
                await asyncio.sleep(0.3)
                assert waiting.taken and not waiting.future.done()  # the lane's, computing in the stopped child
            await asyncio.wait_for(waiting.future, 10)

        asyncio.run(main())


def test_newcomers_windows_queued_before_an_established_session_streams_go_to_the_lane(model):
    """A newcomer's window left queued at a cold start becomes the lane's the moment an established
    session streams: that session's window wakes the lane (the newcomer's slot may only replace its
    waiting window, which wakes nobody). No workers here, so only the lane can take it."""
    with started(model, workers=0) as (engine, _):

        async def main():
            newcomer = engine.submit(window(model, 1), probation=True)
            await asyncio.sleep(0.3)
            assert not newcomer.taken  # nobody established: not the lane's
            established = engine.submit(window(model, 2), probation=False)
            assert (await asyncio.wait_for(newcomer.future, 10)).outputs.shape == (1, model.pred_len)
            engine.cancel(established)

        asyncio.run(main())


def test_newcomers_windows_left_queued_when_established_sessions_stop_go_to_the_workers(model):
    """The lane busy (its child stopped) while established sessions stream: the newcomers' windows
    queued meanwhile are the workers' once no established window came for ESTABLISHED_STREAMING_S,
    with no new window to wake them (a newcomer's slot may only replace its waiting one)."""
    with started(model) as (engine, _):
        child = engine.probation_process

        async def main():
            with paused(child):
                await forecast(engine, window(model, 1), probation=False)
                held = engine.submit(window(model, 2), probation=True)
                await asyncio.sleep(0.1)
                assert held.taken  # the lane's, in the stopped child
                queued = [engine.submit(window(model, seed), probation=True).future for seed in (3, 4)]
                done, _ = await asyncio.wait(queued, timeout=ESTABLISHED_STREAMING_S + 3)
                assert len(done) == 2, "newcomers' windows stalled after the established sessions stopped"
            await asyncio.wait_for(held.future, 10)

        asyncio.run(main())


@pytest.mark.parametrize("flag", ["--probation-process", "--no-probation-process"])
def test_a_server_runs_one_probation_process_per_model_unless_told_not_to(flag):
    if not (MODELS / "focalgatednet").is_dir():
        pytest.skip(f"no model repository at {MODELS} (set KNEECAST_TEST_MODELS)")
    with ServerProcess(["--model-repository", str(MODELS), "--warmup-runs", "1", flag]) as server:
        children = process_tree(server.pid)[1:]
        idle = [pid for pid in children if hasattr(os, "SCHED_IDLE") and os.sched_getscheduler(pid) == os.SCHED_IDLE]
        up = [line for line in httpx.get(f"{server.http_url}/metrics").text.splitlines() if line.startswith("kneecast_probation_process_up{")]
        served = len(ModelRepository(MODELS).names())
        if flag == "--probation-process":
            assert len(idle) == served and all(line.endswith(" 1.0") for line in up) and len(up) == served
        else:
            assert children == [] and all(line.endswith(" 0.0") for line in up)
    deadline = time.monotonic() + 10
    while any(map(running, children)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(map(running, children))  # they ended with the server

