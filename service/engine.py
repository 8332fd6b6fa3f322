"""The inference engine: one onnxruntime session per model behind a Triton-like dynamic batcher.

Windows from every WebSocket session and HTTP request go into one queue; a worker thread takes up to
`max_batch` windows, waiting at most `max_queue_delay` after the oldest one arrived for more to come,
runs them as one batch and resolves each caller's asyncio future with `loop.call_soon_threadsafe`.
`workers` such threads share the queue and the one onnxruntime session (its `run` is thread-safe), so
a batch can start while another is computing. The event loop never waits on onnxruntime (which
releases the GIL while it computes).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque

import numpy as np
import onnxruntime as ort

from .metrics import Metrics
from .repository import LoadedModel, ModelRepository
from .settings import Settings

GRAPH_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


def session_options(settings: Settings) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = settings.intra_op_threads
    options.inter_op_num_threads = settings.inter_op_threads
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    level = settings.graph_optimization or ("all" if settings.variant == "int8" else "basic")
    options.graph_optimization_level = GRAPH_LEVELS[level]
    spin = "1" if settings.spinning else "0"
    options.add_session_config_entry("session.intra_op.allow_spinning", spin)
    options.add_session_config_entry("session.inter_op.allow_spinning", spin)
    return options


def load_model(settings: Settings) -> LoadedModel:
    """The configured model, verified; raises repository.ModelArtifactError naming file and problem."""
    return ModelRepository(settings.model_repository).load(
        settings.model_name, settings.model_version, settings.variant, session_options(settings)
    )


class WorkItem:
    """One request to the engine: n windows, their future, and (for streaming) a replaceable payload."""

    __slots__ = ("windows", "n", "future", "loop", "t_enqueued", "t_submit", "taken", "context", "outputs", "queue_s", "inference_s", "batch_size")

    def __init__(self, windows: np.ndarray, loop: asyncio.AbstractEventLoop, context: object = None):
        self.windows = windows  # float32 [n, seq_len, channels]
        self.n = len(windows)
        self.loop = loop
        self.future: asyncio.Future = loop.create_future()
        self.t_enqueued = self.t_submit = time.perf_counter()
        self.taken = False
        self.context = context  # the caller's data about the window (seq, receive time); replaced with it


def _resolve(future: asyncio.Future, item: WorkItem, error: BaseException | None) -> None:
    if future.done():  # the caller went away (disconnect, cancelled request)
        return
    if error is None:
        future.set_result(item)
    else:
        future.set_exception(error)


class InferenceEngine:
    def __init__(self, model: LoadedModel, metrics: Metrics, max_batch: int, max_queue_delay_s: float, workers: int = 1):
        self.model, self.metrics = model, metrics
        self.max_batch, self.max_queue_delay_s = max_batch, max_queue_delay_s
        self._queue: deque[WorkItem] = deque()
        self._queued_windows = 0
        self._cond = threading.Condition()
        self._stopping = False
        self._threads = [
            threading.Thread(target=self._work, name=f"kneecast-engine-{model.name}-{i}", daemon=True) for i in range(workers)
        ]
        self.ready = False

    # --- lifecycle -----------------------------------------------------------------------------

    def warmup(self, runs: int) -> None:
        """Run every batch size the batcher can form a few times, so the first client pays nothing."""
        window = np.zeros((1, self.model.seq_len, self.model.n_channels), dtype=np.float32)
        sizes = sorted({1, 2, 4, 8, self.max_batch} & set(range(1, self.max_batch + 1)))
        for _ in range(runs):
            for size in sizes:
                self.model.run(np.repeat(window, size, axis=0))

    def start(self) -> None:
        for thread in self._threads:
            thread.start()
        self.ready = True

    def stop(self) -> None:
        """Finish what is queued, then end the workers."""
        self.ready = False
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for thread in self._threads:
            if thread.is_alive():
                thread.join()

    # --- called on the event loop ------------------------------------------------------------------

    def submit(self, windows: np.ndarray, context: object = None) -> WorkItem:
        item = WorkItem(windows, asyncio.get_running_loop(), context)
        with self._cond:
            self._queue.append(item)
            self._queued_windows += item.n
            self._cond.notify()
        return item

    def replace(self, item: WorkItem, windows: np.ndarray, context: object) -> bool:
        """Swap a still-waiting item's windows for fresher ones; False if the worker already took it."""
        with self._cond:
            if item.taken:
                return False
            item.windows, item.context, item.t_submit = windows, context, time.perf_counter()
            return True

    # --- the worker thread ---------------------------------------------------------------------

    def _take_batch(self) -> list[WorkItem] | None:
        with self._cond:
            while not self._queue:
                if self._stopping:
                    return None
                self._cond.wait()
            if self.max_queue_delay_s > 0:
                deadline = self._queue[0].t_enqueued + self.max_queue_delay_s
                while self._queued_windows < self.max_batch and not self._stopping:
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    self._cond.wait(remaining)
            batch, total = [], 0
            while self._queue and (not batch or total + self._queue[0].n <= self.max_batch):
                item = self._queue.popleft()
                item.taken = True
                batch.append(item)
                total += item.n
            self._queued_windows -= total
            return batch

    def _work(self) -> None:
        while (batch := self._take_batch()) is not None:
            self._run(batch)

    def _run(self, batch: list[WorkItem]) -> None:
        total = sum(item.n for item in batch)
        windows = batch[0].windows if len(batch) == 1 else np.concatenate([item.windows for item in batch])
        start = time.perf_counter()
        error = None
        try:
            outputs = self.model.run(windows)
        except Exception as exc:  # onnxruntime's error types vary; the callers get it as inference_failed
            error, outputs = exc, None
        inference_s = time.perf_counter() - start
        self.metrics.inference_m.observe(inference_s)
        self.metrics.batch_size_m.observe(total)
        offset = 0
        for item in batch:
            item.queue_s, item.inference_s, item.batch_size = start - item.t_submit, inference_s, total
            self.metrics.queue_wait_m.observe(item.queue_s)
            if outputs is not None:
                item.outputs = outputs[offset : offset + item.n]
            offset += item.n
            item.loop.call_soon_threadsafe(_resolve, item.future, item, error)
