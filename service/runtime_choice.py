"""`--runtime auto`: which runtime and precision serve a model on this machine, chosen at start.

Which is fastest depends on the CPU (AMX, AVX512-BF16, VNNI) and on the load: OpenVINO's bf16 can be
1.75 x faster than onnxruntime's fp32 for one window alone and gain nothing with both cores busy.
So at start each candidate the model admits is opened and timed the way the engine will run it:
`workers` threads calling it at once, the figure being the time one worker spends per window while
all do (its batch-1 p50 alone is reported beside it); ROUNDS rounds of TIMING_S each, the candidates
in turn, the median kept, so a burst of load on the machine hits every candidate alike. onnxruntime fp32 is the default
and the reference; another candidate is chosen only when it costs at least MARGIN less, so two
candidates within noise of each other never flip from one start to the next.

Admission, from what export recorded (the manifest), never from a guess: onnxruntime fp32 always;
OpenVINO fp32 when its parity check passed (within the manifest's tolerance of PyTorch); a reduced
precision (onnxruntime int8, OpenVINO bf16 or int8) when its parity check passed and its accuracy
against the true future moved by at most MAE_DELTA_BOUND_DEG at every horizon. A candidate whose
runtime is not installed or whose precision this CPU lacks is listed with the reason.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from kneecast.manifest import Manifest

CANDIDATES = (("onnxruntime", "fp32"), ("onnxruntime", "int8"), ("openvino", "fp32"), ("openvino", "bf16"), ("openvino", "int8"))
REFERENCE = ("onnxruntime", "fp32")
MAE_DELTA_BOUND_DEG = 0.01  # a reduced precision may move the MAE by this much at any horizon
TIMING_S = 0.25  # per candidate and round, with every worker busy
ROUNDS = 3  # the candidates timed in turn this many times; the median counts
MARGIN = 0.15  # another candidate must cost this share less than onnxruntime fp32 to be chosen


@dataclass
class Candidate:
    """One runtime and precision a model could be served on, and what was found about it."""

    runtime: str
    variant: str
    refused: str | None = None  # why it is not admitted (None: admitted and timed)
    loaded_ms: float | None = None  # one worker's time per window while all workers run at once
    p50_ms: float | None = None  # batch-1 median with nothing else running

    @property
    def label(self) -> str:
        return f"{self.runtime} {self.variant}"

    def record(self) -> dict:
        return {"runtime": self.runtime, "variant": self.variant, "refused": self.refused,
                "loaded_ms_per_window": self.loaded_ms, "p50_ms": self.p50_ms}  # fmt: skip


@dataclass
class RuntimeChoice:
    """What serves a model and why: `by` "auto" (timed at start) or "pinned" (a flag or the manifest)."""

    runtime: str
    variant: str
    by: str
    candidates: list[Candidate]

    def record(self) -> dict:
        return {"chosen": f"{self.runtime} {self.variant}", "by": self.by, "candidates": [c.record() for c in self.candidates]}


def refusal(manifest: Manifest, runtime: str, variant: str) -> str | None:
    """Why export's records do not admit this candidate, or None."""
    if (runtime, variant) == REFERENCE:
        return None
    if variant != "bf16" and variant not in manifest.files:
        return f"the repository has no {variant} file"
    if runtime == "onnxruntime":  # int8: its accuracy against the true future, recorded by quantization
        accuracy = (manifest.quantization.accuracy or {}) if manifest.quantization else {}
        deltas = [abs(h["mae_delta_deg"]) for h in accuracy.get("per_horizon_ms", {}).values()]
        if not deltas:
            return "export recorded no int8 accuracy"
        return None if max(deltas) <= MAE_DELTA_BOUND_DEG else f"int8 moves the MAE by {max(deltas):.3f} deg > {MAE_DELTA_BOUND_DEG}"
    records = [r for r in manifest.parity.runtimes or [] if (r.runtime, r.variant) == (runtime, variant)]
    if not records:
        return "export did not check it (export with the openvino extra installed)"
    r = records[0]
    if not r.passed:
        return "it failed its parity check at export"
    if variant != "fp32" and (r.worst_mae_delta_deg is None or abs(r.worst_mae_delta_deg) > MAE_DELTA_BOUND_DEG):
        return f"{variant} moves the MAE by {r.worst_mae_delta_deg} deg > {MAE_DELTA_BOUND_DEG}"
    return None


def timing_windows(manifest: Manifest, n: int = 8) -> np.ndarray:
    """Deterministic windows of the model's shape (timing does not depend on their values)."""
    return np.random.default_rng(0).normal(size=(n, manifest.seq_len, len(manifest.channels))).astype(np.float32)


def time_backend(backend, windows: np.ndarray, workers: int, seconds: float = TIMING_S) -> tuple[float, float]:
    """(one worker's ms per window with `workers` threads running it at once, batch-1 p50 ms alone)."""
    for window in windows:  # warm
        backend.run(window[None])
    alone = []
    deadline = time.perf_counter() + seconds / 3
    while time.perf_counter() < deadline or len(alone) < 5:
        t0 = time.perf_counter()
        backend.run(windows[len(alone) % len(windows)][None])
        alone.append(time.perf_counter() - t0)
    counts = [0] * workers
    together = threading.Barrier(workers + 1)  # every worker starts at once, however late its thread began

    def work(i: int) -> None:
        together.wait()
        while True:  # one run at least: a thread that started late still counts in "every worker busy"
            backend.run(windows[counts[i] % len(windows)][None])
            counts[i] += 1
            if time.perf_counter() >= stop:
                return

    threads = [threading.Thread(target=work, args=(i,)) for i in range(workers)]
    for t in threads:
        t.start()
    began = time.perf_counter()
    stop = began + seconds
    together.wait()
    for t in threads:
        t.join()
    wall = time.perf_counter() - began
    return 1e3 * wall * workers / max(sum(counts), 1), 1e3 * float(np.median(alone))


def time_candidates(backends: dict[str, object], candidates: list[Candidate], windows: np.ndarray, workers: int) -> None:
    """Time every admitted candidate (`backends` by label) in ROUNDS interleaved rounds; medians kept."""
    timings: dict[str, list[tuple[float, float]]] = {label: [] for label in backends}
    for _ in range(ROUNDS):
        for label, backend in backends.items():
            timings[label].append(time_backend(backend, windows, workers))
    for candidate in candidates:
        if candidate.label in timings:
            candidate.loaded_ms = float(np.median([t[0] for t in timings[candidate.label]]))
            candidate.p50_ms = float(np.median([t[1] for t in timings[candidate.label]]))


def choose(candidates: list[Candidate]) -> Candidate:
    """The admitted candidate with the least loaded time, if it beats the reference by MARGIN."""
    timed = [c for c in candidates if c.refused is None and c.loaded_ms is not None]
    reference = next((c for c in timed if (c.runtime, c.variant) == REFERENCE), None)
    best = min(timed, key=lambda c: c.loaded_ms)
    if reference is not None and best.loaded_ms > (1.0 - MARGIN) * reference.loaded_ms:
        return reference
    return best
