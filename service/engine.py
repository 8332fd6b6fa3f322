"""The inference engine: one onnxruntime session per model behind a Triton-like dynamic batcher.

Windows from every WebSocket session and HTTP request for this model go into one queue; a worker
thread forms a batch (service.batching: at most `max_batch` windows, waiting at most
`max_queue_delay` after the oldest arrived), runs it and resolves each caller's asyncio future with
`loop.call_soon_threadsafe`. `workers` such threads share the queue and the one onnxruntime session
(its `run` is thread-safe), so a batch can start while another is computing. While established
sessions stream, one worker of several is kept from the windows of new sessions (on probation,
service.slots; batching.probation_allowed), so a running controller's window never waits behind a
newcomer's inference. The event loop never waits on onnxruntime (which releases the GIL while it
computes).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from kneecast.manifest import ServingPolicy

from .backends import VARIANT_FILES, BackendUnavailable, open_backend, session_options, verify_only_options
from .batching import next_batch, probation_allowed, wait_s
from .metrics import ModelMetrics
from .repository import LoadedModel, ModelArtifactError, ModelRepository
from .runtime_choice import CANDIDATES, Candidate, RuntimeChoice, choose, refusal, time_candidates, timing_windows
from .settings import Settings, resolve_serving

# A window from an established session this recent keeps the workers from windows on probation
# (service.batching.probation_allowed): a controller streams every few milliseconds.
ESTABLISHED_STREAMING_S = 1.0
log = logging.getLogger("kneecast.service")


def load_model(settings: Settings, name: str, version: int | None = None) -> LoadedModel:
    """One model, verified and opened with its serving config on its runtime (service.backends); raises
    repository.ModelArtifactError naming file and problem. The manifest (read and validated once) comes
    first: its serving block's variant picks the file (bf16 runs the fp32 file), its runtime the backend.
    A runtime or variant left "auto" is chosen among the candidates by timing them (service.runtime_choice)."""
    repository = ModelRepository(settings.model_repository)
    manifest = repository.manifest(name, version)
    serving = resolve_serving(settings, manifest.serving or ServingPolicy())
    if "auto" not in (serving.runtime, serving.variant):
        model = open_candidate(repository, manifest, serving, serving.runtime, serving.variant)
        return replace(model, choice=RuntimeChoice(serving.runtime, serving.variant, "pinned", []))
    candidates, opened = [], {}
    for runtime, variant in CANDIDATES:
        if serving.runtime not in ("auto", runtime) or serving.variant not in ("auto", variant):
            continue
        candidate = Candidate(runtime, variant, refusal(manifest, runtime, variant))
        candidates.append(candidate)
        if candidate.refused is not None:
            continue
        try:
            opened[candidate.label] = open_candidate(repository, manifest, serving, runtime, variant)
        except BackendUnavailable as error:  # not installed, or this CPU lacks the precision
            candidate.refused = str(error).split(": ", 1)[-1]
            continue
    if not opened:
        raise ModelArtifactError(f"{name}: no runtime can serve it: " + "; ".join(f"{c.label}: {c.refused}" for c in candidates))
    time_candidates({label: model.backend for label, model in opened.items()}, candidates, timing_windows(manifest), serving.inference_workers)
    best = choose(candidates)
    choice = RuntimeChoice(best.runtime, best.variant, "auto", candidates)
    log.info("%s version %s: serving %s, chosen by timing (%s)", manifest.name, manifest.version, best.label,
             ", ".join(f"{c.label} {c.loaded_ms:.2f} ms" if c.refused is None else f"{c.label}: {c.refused}" for c in candidates))
    return replace(opened[best.label], choice=choice)


def open_candidate(repository: ModelRepository, manifest, serving, runtime: str, variant: str) -> LoadedModel:
    """The model verified and opened as `variant` on `runtime` with the serving config's threads."""
    graph = serving.graph_optimization or ("all" if variant == "int8" else "basic")
    options = session_options(serving.intra_op_threads, serving.inter_op_threads, graph, serving.spinning) \
        if runtime == "onnxruntime" else verify_only_options()  # fmt: skip
    checked = repository.open(manifest, VARIANT_FILES[variant], options)
    backend = open_backend(runtime, checked, variant, serving.intra_op_threads, serving.inference_workers)
    return replace(checked, variant=variant, backend=backend, runtime=runtime)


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
    def __init__(self, model: LoadedModel, metrics: ModelMetrics, max_batch: int, max_queue_delay_s: float, workers: int = 1):
        self.model, self.metrics = model, metrics
        self.max_batch, self.max_queue_delay_s = max_batch, max_queue_delay_s
        self._queue: deque[WorkItem] = deque()
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._stopping = False
        self._probation_batches = 0  # batches with windows on probation that workers are running now
        self._established_until = 0.0  # perf_counter until which established sessions count as streaming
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
        with self._lock:
            self._stopping = True
            self._wake.notify_all()
        for thread in self._threads:
            if thread.is_alive():
                thread.join()

    # --- called on the event loop ------------------------------------------------------------------

    def submit(self, windows: np.ndarray, context: WindowContext | None = None, probation: bool = False) -> WorkItem:
        item = WorkItem(windows, asyncio.get_running_loop(), context, probation)
        with self._lock:
            if not probation:
                self._established_until = item.t_enqueued + ESTABLISHED_STREAMING_S
            self._queue.append(item)
            self._wake.notify()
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

    def take_batch(self) -> list[WorkItem] | None:
        """Block until a batch is due (service.batching), pop it; None once stopping and drained."""
        with self._lock:
            while True:
                now = time.perf_counter()
                probation = self._stopping or probation_allowed(self._probation_batches, len(self._threads), now,
                                                                self._established_until)  # fmt: skip
                if self._stopping and not self._queue:
                    return None
                delay = 0.0 if self._stopping else wait_s(self._queue, self.max_batch, self.max_queue_delay_s, now, probation)
                if delay == 0.0 and (batch := next_batch(self._queue, self.max_batch, probation)):
                    self._probation_batches += any(item.probation for item in batch)
                    return batch
                if delay > 0.0:  # a worker kept from newcomers' windows is woken when a probation batch ends
                    self._wake.wait(None if math.isinf(delay) else delay)

    def run_batch(self, batch: list[WorkItem]) -> None:
        """Run one batch and hand each item its outputs (or the error) on its own event loop."""
        total = sum(item.n for item in batch)
        windows = batch[0].windows if len(batch) == 1 else np.concatenate([item.windows for item in batch])
        start = time.perf_counter()
        error = None
        try:
            outputs = self.model.run(windows)
        except Exception as exc:  # onnxruntime's error types vary; the callers get it as inference_failed
            error, outputs = exc, None
        inference_s = time.perf_counter() - start
        if any(item.probation for item in batch):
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

    def _work(self) -> None:
        while (batch := self.take_batch()) is not None:
            self.run_batch(batch)
