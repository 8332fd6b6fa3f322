"""`--runtime auto`'s rules (service/runtime_choice.py): what export's records admit, and the choice with
its margin, so two candidates within noise of each other never flip the served runtime."""

from __future__ import annotations

import threading

import numpy as np

from kneecast.manifest import load_manifest
from kneecast.service.runtime_choice import MARGIN, Candidate, choose, refusal, time_backend
from tests.common import MODELS


def test_export_records_admit_what_moved_the_mae_by_at_most_a_hundredth_of_a_degree():
    synthetic = load_manifest(MODELS / "focalgatednet" / "1" / "manifest.json")
    assert [refusal(synthetic, *c) for c in [("onnxruntime", "fp32"), ("onnxruntime", "int8"), ("openvino", "fp32"),
                                              ("openvino", "bf16"), ("openvino", "int8")]] == [None] * 5  # fmt: skip
    real = load_manifest(MODELS / "focalgatednet-biomechzoo" / "2" / "manifest.json")
    assert refusal(real, "onnxruntime", "int8") == "int8 moves the MAE by 0.059 deg > 0.01"  # 100 ms, recorded at export
    unchecked = synthetic.model_copy(update={"parity": synthetic.parity.model_copy(update={"runtimes": None})})
    assert refusal(unchecked, "openvino", "bf16").startswith("export did not check it")
    no_int8 = synthetic.model_copy(update={"files": {"fp32": synthetic.files["fp32"]}})
    assert refusal(no_int8, "openvino", "int8") == "the repository has no int8 file"


def test_another_runtime_is_chosen_only_when_it_beats_onnxruntime_fp32_by_the_margin():
    def candidates(other_ms: float) -> list[Candidate]:
        return [Candidate("onnxruntime", "fp32", loaded_ms=1.0), Candidate("onnxruntime", "int8", refused="worse accuracy"),
                Candidate("openvino", "bf16", loaded_ms=other_ms)]  # fmt: skip

    assert choose(candidates(1.0 - MARGIN + 0.01)).label == "onnxruntime fp32"  # within noise: the reference stays
    assert choose(candidates(1.0 - MARGIN - 0.01)).label == "openvino bf16"
    assert choose([Candidate("openvino", "bf16", loaded_ms=2.0)]).label == "openvino bf16"  # the reference not among them


def test_timing_runs_every_worker_at_once():
    class Counting:
        def __init__(self):
            self.threads = set()

        def run(self, windows):
            self.threads.add(threading.get_ident())
            return windows.sum(axis=(1, 2))

    backend = Counting()
    loaded_ms, p50_ms = time_backend(backend, np.zeros((2, 4, 3), np.float32), workers=3, seconds=0.05)
    assert len(backend.threads) == 4 and loaded_ms > 0 and p50_ms > 0  # the caller (alone), then 3 workers
