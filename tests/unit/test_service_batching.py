"""Batch formation (service.batching) and the streaming slot (service.slots), without a server or threads.

The slot tests drive a real engine (the bundled model, real onnxruntime) one worker step at a time,
so every interleaving of PROTOCOL §1.6 is reproduced exactly rather than hoped for under load.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import time
from collections import deque

import numpy as np
import pytest

from kneecast.service.batching import next_batch, probation_allowed, wait_s
from kneecast.service.engine import InferenceEngine, WindowContext, WorkItem
from kneecast.service.metrics import Metrics
from kneecast.service.repository import ModelRepository
from kneecast.service.slots import MAX_IN_FLIGHT, StreamSlot
from tests.common import MODELS



@pytest.fixture
def loop():
    loop = asyncio.new_event_loop()
    yield loop
    loop.close()


def items(loop, *sizes: int, t: float = 0.0) -> deque[WorkItem]:
    queue = deque(WorkItem(np.zeros((n, 1, 1), np.float32), loop) for n in sizes)
    for item in queue:
        item.t_enqueued = t
    return queue


def test_next_batch_fills_up_to_max_batch_in_arrival_order(loop):
    queue = items(loop, 1, 2, 1, 3)
    first = next_batch(queue, 4)
    assert [item.n for item in first] == [1, 2, 1] and all(item.taken for item in first)
    assert [item.n for item in queue] == [3] and not queue[0].taken
    assert [item.n for item in next_batch(queue, 4)] == [3] and not queue
    assert next_batch(queue, 4) == []


def test_an_item_larger_than_max_batch_goes_alone(loop):
    queue = items(loop, 7, 1)
    assert [item.n for item in next_batch(queue, 2)] == [7]
    assert [item.n for item in next_batch(queue, 2)] == [1]


def test_cancelled_items_are_dropped_before_inference(loop):
    queue = items(loop, 1, 1, 1, 1)
    queue[0].cancelled = queue[2].cancelled = True
    dropped, kept = list(queue)[0::2], list(queue)[1::2]
    assert next_batch(queue, 2) == kept and not queue  # the two live items fill the batch of 2
    assert not any(item.taken for item in dropped)


def test_items_on_probation_yield_to_the_others(loop):
    """A new session's windows (probation) run on what the established sessions leave, in arrival order."""
    queue = items(loop, 1, 1, 1, 1, 1)
    first, second, third, fourth, fifth = queue
    first.probation = second.probation = fifth.probation = True
    assert next_batch(queue, 2) == [third, fourth]  # the established ones, though they arrived later
    assert next_batch(queue, 2) == [first, second]  # then probation, oldest first
    assert next_batch(queue, 2) == [fifth] and not queue


def test_probation_fills_what_the_established_leave_and_never_jumps_one(loop):
    queue = items(loop, 1, 1)
    newcomer, established = queue
    newcomer.probation = True
    assert next_batch(queue, 2) == [established, newcomer] and not queue  # room left after the established one
    queue = items(loop, 1, 1, 2)
    newcomer, established, large = queue
    newcomer.probation = True
    assert next_batch(queue, 2) == [established]  # the next established item does not fit: the batch ends
    assert next_batch(queue, 2) == [large]
    assert next_batch(queue, 2) == [newcomer]
    queue = items(loop, 1, 2)
    cancelled, alone = queue
    cancelled.probation = cancelled.cancelled = True
    assert next_batch(queue, 2) == [alone] and not queue  # a cancelled probation item is dropped too


def test_while_established_sessions_stream_one_worker_is_kept_from_probation():
    streaming, idle = dict(now=1.0, established_until=2.0), dict(now=3.0, established_until=2.0)
    assert probation_allowed(0, 2, **streaming) and not probation_allowed(1, 2, **streaming)
    assert probation_allowed(1, 3, **streaming) and not probation_allowed(2, 3, **streaming)
    assert probation_allowed(0, 1, **streaming)  # a single worker is never kept: newcomers would starve
    assert probation_allowed(1, 2, **idle) and probation_allowed(2, 2, **idle)  # nobody established: every worker


def test_a_worker_kept_from_probation_takes_only_the_established_and_waits_for_them(loop):
    queue = items(loop, 1, 1, 1, t=1.0)
    newcomer, established, later = queue
    newcomer.probation = later.probation = True
    assert wait_s(queue, 1, 0.0, now=1.0, probation=False) == 0.0
    assert next_batch(queue, 1, probation=False) == [established]
    assert list(queue) == [newcomer, later] and not newcomer.taken  # still queued: their sessions may replace them
    assert wait_s(queue, 1, 0.0, now=1.0, probation=False) == math.inf  # nothing it may take: sleep until notified
    assert next_batch(queue, 1, probation=False) == [] and len(queue) == 2
    assert next_batch(queue, 1) == [newcomer]


def test_wait_s_waits_for_a_full_batch_until_the_oldest_item_is_due(loop):
    assert wait_s(deque(), 4, 0.002, now=1.0) == math.inf  # nothing to do: sleep until notified
    assert wait_s(items(loop, 1, t=1.0), 4, 0.0, now=1.0) == 0.0  # no queue delay: run at once
    assert wait_s(items(loop, 1, t=1.0), 4, 0.002, now=1.0005) == pytest.approx(0.0015)
    assert wait_s(items(loop, 1, t=1.0), 4, 0.002, now=1.01) == 0.0  # the oldest waited long enough
    assert wait_s(items(loop, 2, 2, t=1.0), 4, 0.002, now=1.0) == 0.0  # a full batch is queued


@pytest.fixture(scope="module")
def model():
    return ModelRepository(MODELS).load("focalgatednet")


def stale_total(metrics: Metrics) -> float:
    return metrics.registry.get_sample_value("kneecast_stale_windows_replaced_total", {"model": "focalgatednet", "version": "1"})


def test_slot_freshest_window_in_flight_limit_and_in_order_delivery(model):
    """PROTOCOL §1.6 step by step: replace the waiting window, drop beyond two in flight, never send out of order."""
    metrics = Metrics()
    engine = InferenceEngine(model, metrics.for_model(model.name, model.version, model.variant, model.runtime), max_batch=4, max_queue_delay_s=0)
    rng = np.random.default_rng(0)
    window = {seq: rng.standard_normal((1, model.seq_len, model.n_channels)).astype(np.float32) for seq in range(10, 60, 10)}

    def offer(slot: StreamSlot, seq: int, superseded: int = 0) -> WorkItem | None:
        return slot.offer(window[seq], WindowContext(seq, 0.0), superseded)

    async def main():
        slot = StreamSlot(engine)
        a = offer(slot, 10)
        assert a is not None and offer(slot, 20, superseded=2) is None  # replaces the waiting window
        assert a.context.seq == 20 and np.shares_memory(a.windows, window[20]) and slot.stale == 3
        assert engine.take_batch() == [a]  # a worker takes it: no longer replaceable
        b = offer(slot, 30)
        assert b is not None and b is not a and offer(slot, 40) is None and b.context.seq == 40
        assert engine.take_batch() == [b] and len(slot.in_flight) == MAX_IN_FLIGHT
        assert offer(slot, 50) is None and slot.stale == 5  # two in flight: dropped
        engine.run_batch([b])  # a second worker finishes the newer window first
        await b.future
        assert slot.in_order(b) and slot.take_stale() == 5 and slot.stale == 0
        slot.release(b)
        engine.run_batch([a])
        await a.future
        assert not slot.in_order(a) and slot.stale == 1  # overtaken: stale, never sent
        slot.release(a)
        np.testing.assert_allclose(b.outputs, model.run(window[40]), atol=1e-5)
        assert slot.in_flight == [] and slot.waiting is None
        assert stale_total(metrics) == 6

    asyncio.run(main())


def test_a_closed_slots_windows_are_never_computed(model):
    metrics = Metrics()
    engine = InferenceEngine(model, metrics.for_model(model.name, model.version, model.variant, model.runtime), max_batch=4, max_queue_delay_s=0)
    zeros = np.zeros((1, model.seq_len, model.n_channels), np.float32)

    async def main():
        gone, alive = StreamSlot(engine), StreamSlot(engine)
        lost = gone.offer(zeros, WindowContext(127, 0.0))
        kept = alive.offer(zeros, WindowContext(127, 0.0))
        gone.close()
        assert lost.cancelled and engine.take_batch() == [kept] and not lost.taken

    asyncio.run(main())
    assert metrics.registry.get_sample_value("kneecast_batch_size_count", {"model": "focalgatednet", "version": "1"}) == 0


def test_a_new_sessions_windows_yield_to_an_established_sessions_until_probation_ends(model):
    metrics = Metrics()
    engine = InferenceEngine(model, metrics.for_model(model.name, model.version, model.variant, model.runtime), max_batch=1, max_queue_delay_s=0)
    zeros = np.zeros((1, model.seq_len, model.n_channels), np.float32)

    async def main():
        established, newcomer = StreamSlot(engine), StreamSlot(engine, probation_s=60.0)
        now = time.perf_counter()
        first = newcomer.offer(zeros, WindowContext(127, now))
        second = established.offer(zeros, WindowContext(127, now))
        assert first.probation and not second.probation
        assert engine.take_batch() == [second] and engine.take_batch() == [first]
        later = StreamSlot(engine, probation_s=60.0)
        assert not later.offer(zeros, WindowContext(127, now + 61.0)).probation  # its probation is over

    asyncio.run(main())


def test_a_second_worker_waits_for_the_established_while_a_newcomers_window_computes(model):
    """Two workers, a newcomer's window computing on one: the other does not start the next newcomer's
    window while an established session streams, and takes it once the first is done; on a cold start
    (nobody established) both workers take newcomers' windows."""
    metrics = Metrics()
    engine = InferenceEngine(model, metrics.for_model(model.name, model.version, model.variant, model.runtime), max_batch=1, max_queue_delay_s=0,
                             workers=2)  # fmt: skip
    zeros = np.zeros((1, model.seq_len, model.n_channels), np.float32)

    async def cold_start():
        first, second = engine.submit(zeros, probation=True), engine.submit(zeros, probation=True)
        assert engine.take_batch() == [first] and engine.take_batch() == [second]  # one on each worker
        engine.run_batch([first])
        engine.run_batch([second])

    async def streaming(worker: concurrent.futures.Executor):
        established = engine.submit(zeros)
        assert engine.take_batch() == [established]
        engine.run_batch([established])
        first, second = engine.submit(zeros, probation=True), engine.submit(zeros, probation=True)
        assert engine.take_batch() == [first]
        kept = worker.submit(engine.take_batch)  # the second worker
        await asyncio.sleep(0.3)
        assert not kept.done()  # kept for the established session
        again = engine.submit(zeros)
        assert await asyncio.wait_for(asyncio.wrap_future(kept), 5) == [again]
        kept = worker.submit(engine.take_batch)
        await asyncio.sleep(0.3)
        assert not kept.done()
        engine.run_batch([first])  # the newcomer's window is done: the waiting worker may take the next
        assert await asyncio.wait_for(asyncio.wrap_future(kept), 5) == [second]

    asyncio.run(cold_start())
    with concurrent.futures.ThreadPoolExecutor(1) as worker:
        try:
            asyncio.run(streaming(worker))
        finally:
            engine.stop()  # wakes a worker still blocked, had the test failed


def test_one_batch_resolves_every_item_with_its_own_rows_or_the_batchs_error(model):
    """A worker resolves a whole batch in one event-loop wake-up: each caller gets its own rows of the
    batch's outputs, and a batch that fails fails every one of its callers."""
    metrics = Metrics()
    engine = InferenceEngine(model, metrics.for_model(model.name, model.version, model.variant, model.runtime), max_batch=8, max_queue_delay_s=0)
    rng = np.random.default_rng(1)
    windows = [rng.standard_normal((n, model.seq_len, model.n_channels)).astype(np.float32) for n in (1, 2, 1)]

    async def main():
        items = [engine.submit(w) for w in windows]
        assert engine.take_batch() == items
        engine.run_batch(items)
        for item, w in zip(items, windows):
            await item.future
            assert item.batch_size == 4
            np.testing.assert_allclose(item.outputs, model.run(w), atol=1e-4)
        wrong = [engine.submit(np.zeros((1, model.seq_len, model.n_channels + 1), np.float32)) for _ in range(2)]
        assert engine.take_batch() == wrong
        engine.run_batch(wrong)
        for item in wrong:
            with pytest.raises(Exception, match="invalid dimensions for input: window"):  # onnxruntime's own type
                await item.future

    asyncio.run(main())
