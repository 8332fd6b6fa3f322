"""The inference engine: one onnxruntime session per model behind a Triton-like dynamic batcher.

Windows from every WebSocket session and HTTP request for this model go into one queue; a worker
thread forms a batch (service.batching: at most `max_batch` windows, waiting at most
`max_queue_delay` after the oldest arrived), runs it and resolves each caller's asyncio future with
`loop.call_soon_threadsafe`. `workers` such threads share the queue and the one onnxruntime session
(its `run` is thread-safe), so a batch can start while another is computing. While established
sessions stream, the windows of new sessions (on probation, service.slots) go to one more thread, the
probation lane, which runs them in a child process under SCHED_IDLE (service.probation_process, with
`--probation-process`): on CPU time the running controllers leave. Without that process (the default,
or it could not start, or it died) one worker of several is kept from them (batching.probation_allowed).
The event loop never waits on onnxruntime (which releases the GIL while it computes).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from kneecast.manifest import ServingPolicy

from .backends import VARIANT_FILES, ServedModel, open_backend
from .batching import next_batch, probation_allowed, takes, wait_s
from .metrics import ModelMetrics
from .onnx_session import session_options, verify_only_options
from .probation_process import ProbationProcess, ProbationProcessGone
from .repository import LoadedModel, ModelRepository
from .settings import ModelServing, Settings, resolve_serving

# A window from an established session this recent keeps the workers from windows on probation
# (service.batching.probation_allowed): a controller streams every few milliseconds.
ESTABLISHED_STREAMING_S = 1.0
PROBATION_START_S = 60.0  # the probation process opens its model in about a second; a server under load may take longer
log = logging.getLogger("kneecast.service")


def manifest_policy(repository: ModelRepository, name: str, version: int | None) -> ServingPolicy:
    """A model's `serving` block, read before loading (its variant picks the file to verify and open).
    The manifest model validates the block: a bad one is a ModelArtifactError naming the file."""
    return repository.manifest(name, version).serving or ServingPolicy()


def load_model(settings: Settings, name: str, version: int | None = None) -> ServedModel:
    """One model, verified and opened with its serving config on its runtime (service.backends); raises
    repository.ModelArtifactError naming file and problem. The manifest's serving block is read first:
    its variant picks the file (bf16 runs the fp32 file), its runtime the backend."""
    repository = ModelRepository(settings.model_repository)
    serving = resolve_serving(settings, manifest_policy(repository, name, version))
    options = session_options(serving.intra_op_threads, serving.inter_op_threads, serving.graph_optimization, serving.spinning) \
        if serving.runtime == "onnxruntime" else verify_only_options()  # fmt: skip
    checked = repository.load(name, version, VARIANT_FILES[serving.variant], options)
    backend = open_backend(serving.runtime, checked, serving.variant, serving.intra_op_threads, serving.inference_workers)
    fields = {f: getattr(checked, f) for f in LoadedModel.__dataclass_fields__}
    return ServedModel(**{**fields, "variant": serving.variant}, backend=backend, runtime=serving.runtime)


@dataclass(frozen=True, slots=True)
class WindowContext:
    """A streamed window's identity: its last frame's seq, and when the message completing it arrived."""

    seq: int
    received: float  # time.perf_counter()


class WorkItem:
    """One request to the engine: n windows and their future; a streaming item's window is replaceable
    until a worker takes it, and a cancelled item is dropped before inference."""

    __slots__ = (
        "windows", "n", "future", "loop", "t_enqueued", "t_submit", "probation", "taken", "cancelled", "context",
        "outputs", "queue_s", "inference_s", "batch_size",
    )  # fmt: skip

    def __init__(self, windows: np.ndarray, loop: asyncio.AbstractEventLoop, context: WindowContext | None = None,
                 probation: bool = False):  # fmt: skip
        self.windows = windows  # float32 [n, seq_len, channels]
        self.n = len(windows)
        self.loop = loop
        self.future: asyncio.Future = loop.create_future()
        self.t_enqueued = self.t_submit = time.perf_counter()
        self.probation = probation
        self.taken = self.cancelled = False
        self.context = context


@dataclass
class Inferred:
    outputs: np.ndarray  # [B, pred_len] degrees
    queue_s: float
    inference_s: float


def _resolve(items: list[WorkItem], error: BaseException | None) -> None:
    """On the items' event loop: hand each waiting caller its item (or the batch's error)."""
    for item in items:
        if item.future.done():  # the caller went away (disconnect, cancelled request)
            continue
        if error is None:
            item.future.set_result(item)
        else:
            item.future.set_exception(error)


class InferenceEngine:
    def __init__(self, model: LoadedModel, metrics: ModelMetrics, max_batch: int, max_queue_delay_s: float, workers: int = 1,
                 probation_serving: ModelServing | None = None):  # fmt: skip
        """`probation_serving`: the config the probation process opens the model with; None: no such process."""
        self.model, self.metrics = model, metrics
        self.max_batch, self.max_queue_delay_s = max_batch, max_queue_delay_s
        self._queue: deque[WorkItem] = deque()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)  # the workers
        self._wake_lane = threading.Condition(self._lock)  # the probation lane
        self._stopping = False
        self._probation_batches = 0  # batches with windows on probation that workers are running now
        self._established_until = 0.0  # perf_counter until which established sessions count as streaming
        self._threads = [
            threading.Thread(target=self._work, name=f"kneecast-engine-{model.name}-{i}", daemon=True) for i in range(workers)
        ]
        self._probation_serving = probation_serving
        self.probation_process: ProbationProcess | None = None
        self._isolated = False  # the probation lane runs windows on probation in the probation process
        self._lane = threading.Thread(target=self._work, args=(True,), name=f"kneecast-engine-{model.name}-probation", daemon=True)
        self.ready = False

    # --- lifecycle -----------------------------------------------------------------------------

    def warmup(self, runs: int) -> None:
        """Run every batch size the batcher can form a few times, so the first client pays nothing."""
        window = np.zeros((1, self.model.seq_len, self.model.n_channels), dtype=np.float32)
        sizes = sorted({1, 2, 4, 8, self.max_batch} & set(range(1, self.max_batch + 1)))
        for _ in range(runs):
            for size in sizes:
                self.model.run(np.repeat(window, size, axis=0))

    def spawn_probation_process(self) -> None:
        """Start the probation process, if this engine has one: it opens its model while the server
        warms up (start() waits for it)."""
        if self._probation_serving is not None and self.probation_process is None:
            self.probation_process = ProbationProcess(self._probation_serving, self.model.path)

    def start(self) -> None:
        """Start the workers, and the probation lane once its process has opened the model; a process
        that cannot start is logged and the workers take its part (the server is fully served)."""
        self.spawn_probation_process()
        if self.probation_process is not None:
            try:
                self.probation_process.wait_ready(PROBATION_START_S)
            except ProbationProcessGone as gone:
                log.warning("%s version %s: %s; new sessions' windows run on the engine's workers", self.model.name, self.model.version, gone)
                self.probation_process.close()
                self.probation_process = None
            else:
                log.info("%s version %s: new sessions' windows run in process %s under %s while established sessions stream",
                         self.model.name, self.model.version, self.probation_process.pid, self.probation_process.policy)  # fmt: skip
                self._isolated = True
                self.metrics.probation_process_up.set(1)
                self._lane.start()
        for thread in self._threads:
            thread.start()
        self.ready = True

    def stop(self) -> None:
        """Finish what is queued, then end the workers, the lane and the probation process."""
        self.ready = False
        with self._lock:
            self._stopping = True
            self._wake.notify_all()
            self._wake_lane.notify_all()
        for thread in [*self._threads, self._lane]:
            if thread.is_alive():
                thread.join()
        if self.probation_process is not None:
            self.probation_process.close()
            self.metrics.probation_process_up.set(0)

    # --- called on the event loop ------------------------------------------------------------------

    def submit(self, windows: np.ndarray, context: WindowContext | None = None, probation: bool = False) -> WorkItem:
        item = WorkItem(windows, asyncio.get_running_loop(), context, probation)
        with self._lock:
            streaming = item.t_enqueued < self._established_until
            if not probation:
                self._established_until = item.t_enqueued + ESTABLISHED_STREAMING_S
            self._queue.append(item)
            if self._isolated and (probation or not streaming):  # a newcomer's window, or newcomers' windows become the lane's
                self._wake_lane.notify()
            self._wake.notify()  # a worker kept from a newcomer's window sets its timer for when the established stop
        return item

    def replace(self, item: WorkItem, windows: np.ndarray, context: WindowContext) -> bool:
        """Swap a still-waiting item's windows for fresher ones; False if a worker already took it."""
        with self._lock:
            if item.taken:
                return False
            item.windows, item.context, item.t_submit = windows, context, time.perf_counter()
            return True

    def cancel(self, item: WorkItem) -> None:
        """Nobody waits for this item any more: a worker that has not taken it yet drops it."""
        with self._lock:
            item.cancelled = True

    async def infer(self, windows: np.ndarray) -> Inferred:
        """Run a request's windows in chunks of max_batch, one chunk queued at a time, so a large batch
        request never holds the engine for long: streaming windows get batches in between."""
        windows = np.ascontiguousarray(windows, dtype=np.float32)
        outputs, queue_s, inference_s = [], 0.0, 0.0
        for start in range(0, len(windows), self.max_batch):
            item = self.submit(windows[start : start + self.max_batch])
            try:
                await item.future
            except asyncio.CancelledError:  # the client went away: its windows are not computed
                self.cancel(item)
                raise
            outputs.append(item.outputs)
            queue_s += item.queue_s
            inference_s += item.inference_s
        self.metrics.predict_predictions.inc(len(windows))
        return Inferred(outputs[0] if len(outputs) == 1 else np.concatenate(outputs), queue_s, inference_s)

    # --- the worker's two steps (public so tests can drive the engine without threads) ---------------

    def take_batch(self, lane: bool = False) -> list[WorkItem] | None:
        """Block until a batch is due (service.batching), pop it; None once stopping and drained of what
        this thread takes. The probation lane (`lane`) takes windows on probation only, while established
        sessions stream (or while stopping), and None once its process is gone."""
        wake = self._wake_lane if lane else self._wake
        with self._lock:
            while True:
                if lane and not self._isolated:
                    return None
                now = time.perf_counter()
                established = not lane
                if lane:  # with nobody established (a cold start) the workers serve newcomers, as any window
                    probation = self._stopping or now < self._established_until
                else:
                    probation = self._stopping or probation_allowed(
                        self._probation_batches, len(self._threads), now, self._established_until, self._isolated)
                if self._stopping and not any(takes(item, established, probation) for item in self._queue):
                    return None
                delay = 0.0 if self._stopping else wait_s(self._queue, self.max_batch, self.max_queue_delay_s, now,
                                                          established, probation)  # fmt: skip
                if delay == 0.0 and (batch := next_batch(self._queue, self.max_batch, established, probation)):
                    self._probation_batches += not lane and any(item.probation for item in batch)
                    return batch
                if delay > 0.0:
                    if not (lane or probation) and self._isolated and any(item.probation for item in self._queue):
                        # kept from newcomers' windows only while established sessions stream: when they stop,
                        # take them (their sessions may only replace them, which wakes nobody)
                        delay = min(delay, self._established_until - now)
                    wake.wait(None if math.isinf(delay) else delay)

    def run_batch(self, batch: list[WorkItem], lane: bool = False) -> None:
        """Run one batch (the lane's in the probation process) and hand each item its outputs (or the
        error) on its own event loop."""
        total = sum(item.n for item in batch)
        windows = batch[0].windows if len(batch) == 1 else np.concatenate([item.windows for item in batch])
        start = time.perf_counter()
        error = None
        try:
            outputs = self._run_in_probation_process(windows) if lane else self.model.run(windows)
        except Exception as exc:  # onnxruntime's error types vary; the callers get it as inference_failed
            error, outputs = exc, None
        inference_s = time.perf_counter() - start
        if not lane and any(item.probation for item in batch):
            with self._lock:  # a worker kept from probation windows may take them now
                self._probation_batches -= 1
                self._wake.notify()
        self.metrics.inference.observe(inference_s)
        self.metrics.batch_size.observe(total)
        offset = 0
        for item in batch:
            item.queue_s, item.inference_s, item.batch_size = start - item.t_submit, inference_s, total
            self.metrics.queue_wait.observe(item.queue_s)
            if outputs is not None:
                item.outputs = outputs[offset : offset + item.n]
            offset += item.n
        for loop in {item.loop for item in batch}:  # one wake-up of each event loop per batch, not one per item
            loop.call_soon_threadsafe(_resolve, [item for item in batch if item.loop is loop], error)

    def _run_in_probation_process(self, windows: np.ndarray) -> np.ndarray:
        """The lane's inference; if the process is gone, this batch runs here and the workers take the
        lane's part from now on."""
        try:
            return self.probation_process.run(windows)
        except ProbationProcessGone as gone:
            self._end_isolation(gone)
            return self.model.run(windows)

    def _end_isolation(self, why: BaseException) -> None:
        """The lane stops: the workers take windows on probation again (batching.probation_allowed)."""
        if self._isolated:
            log.error("%s version %s: %s; new sessions' windows run on the engine's workers from now on", self.model.name,
                      self.model.version, why)  # fmt: skip
        with self._lock:
            self._isolated = False
            self._wake.notify_all()
        self.metrics.probation_process_up.set(0)

    def _work(self, lane: bool = False) -> None:
        try:
            while (batch := self.take_batch(lane)) is not None:
                self.run_batch(batch, lane)
        except BaseException as error:
            if lane:  # whatever ended the lane, newcomers' windows must not wait for it
                self._end_isolation(error)
            raise
