"""Batch formation for the engine's queue, as pure functions: no threads, no clock, no onnxruntime.

Modelled on TGI's router (`queue.rs`, `next_batch`): the worker thread asks `wait_s` how long to
wait for more windows, then `next_batch` pops what it will run. Tested in tests/unit/test_service_batching.py.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Protocol


class Queued(Protocol):
    """What batching reads of a queued item (engine.WorkItem)."""

    n: int  # windows in the item
    t_enqueued: float  # perf_counter when it was queued
    probation: bool  # from a streaming session in its first seconds (service.slots): yields to the others
    taken: bool
    cancelled: bool


def takes(item: Queued, probation: bool) -> bool:
    """Does the worker take `item`? Every worker takes established sessions' windows; windows on
    probation only when `probation` (batching.probation_allowed)."""
    return probation or not item.probation


def wait_s(queue: deque[Queued], max_batch: int, max_queue_delay_s: float, now: float, probation: bool = True) -> float:
    """Seconds the worker should still wait before forming a batch: inf when nothing it takes is
    queued, 0 when a batch should start now (a full batch is queued, or the oldest item has waited
    max_queue_delay_s). `probation` False: windows on probation are not the worker's."""
    eligible = queue if probation else [item for item in queue if takes(item, probation)]
    if not eligible:
        return math.inf
    if max_queue_delay_s <= 0 or sum(item.n for item in eligible) >= max_batch:
        return 0.0
    return max(0.0, eligible[0].t_enqueued + max_queue_delay_s - now)


def probation_allowed(probation_batches: int, workers: int, now: float, established_until: float) -> bool:
    """May one of the engine's workers take windows on probation? With nobody established (`now` at or
    after `established_until`: a cold start, everyone reconnecting) every worker may. While established
    sessions stream, one worker of several is kept for them: the others may run probation batches, it
    may not, so a running controller's window never waits behind a newcomer's inference."""
    if now >= established_until:
        return True
    return probation_batches < max(1, workers - 1)


def next_batch(queue: deque[Queued], max_batch: int, probation: bool = True) -> list[Queued]:
    """Pop the next batch: items while their windows fit in max_batch (an item larger than max_batch
    goes alone), those not on probation first, each kind in arrival order. So a session's first seconds
    run on what the established sessions leave, and connection churn (a flood, a reconnect loop) never
    queues ahead of a running controller. Windows on probation the worker may not take (`probation`
    False) stay queued, where their sessions may still replace them with fresher windows.
    Cancelled items (closed sessions, abandoned requests) are popped and dropped before they cost any
    inference."""
    batch, total = [], 0
    for item in sorted(queue, key=lambda item: item.probation):  # stable: arrival order within each kind
        if not item.cancelled and not takes(item, probation):
            continue
        if not item.cancelled and batch and total + item.n > max_batch:
            break
        queue.remove(item)
        if item.cancelled:
            continue
        item.taken = True
        batch.append(item)
        total += item.n
    return batch
