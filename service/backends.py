"""Inference backends: what runs a batch of windows for the engine, one small interface, two runtimes.

`onnxruntime` (the serving install) runs the verified session the repository opened. `openvino` (the
optional extra, `pip install 'kneecast[openvino]'`) compiles the same ONNX file with OpenVINO's CPU
plugin, which can also run the fp32 graph in bf16 where the CPU has it (AVX512-BF16 / AMX): the
`bf16` variant, served from the fp32 file. Both keep one window's forecast independent of its batch
neighbours (no dynamic activation scales). docs/performance.md has the measurements behind the choice
of OpenVINO's own API over onnxruntime's OpenVINO execution provider.
"""

from __future__ import annotations

import logging
import threading
from typing import Protocol

import numpy as np
import onnxruntime as ort

from .repository import LoadedModel, ModelArtifactError

RUNTIMES = ("onnxruntime", "openvino")
# The repository file each served variant runs: bf16 is the fp32 graph computed in bfloat16.
VARIANT_FILES = {"fp32": "fp32", "int8": "int8", "bf16": "fp32"}
OPENVINO_PRECISION = {"fp32": "f32", "int8": "f32", "bf16": "bf16"}  # int8: the QDQ file's int8 ops, the rest fp32
log = logging.getLogger("kneecast.service")
OPENVINO_MISSING = "--runtime openvino needs OpenVINO, which the serving install leaves out: pip install 'kneecast[openvino]'"


GRAPH_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


def session_options(intra_op_threads: int, inter_op_threads: int, graph_optimization: str, spinning: bool) -> ort.SessionOptions:
    """onnxruntime options of a model's resolved serving config (settings.ModelServing's fields)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = inter_op_threads
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = GRAPH_LEVELS[graph_optimization]
    spin = "1" if spinning else "0"
    options.add_session_config_entry("session.intra_op.allow_spinning", spin)
    options.add_session_config_entry("session.inter_op.allow_spinning", spin)
    return options


def verify_only_options() -> ort.SessionOptions:
    """For a file another runtime serves: onnxruntime only checks its graph against the manifest."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    return options


class OnnxRuntimeBackend:
    """One onnxruntime session of the model's one input and output (its `run` is thread-safe)."""

    def __init__(self, session: ort.InferenceSession):
        self.session = session
        self.input_name, self.output_name = session.get_inputs()[0].name, session.get_outputs()[0].name

    def run(self, windows: np.ndarray) -> np.ndarray:
        return self.session.run([self.output_name], {self.input_name: windows})[0]


class Backend(Protocol):
    def run(self, windows: np.ndarray) -> np.ndarray:
        """Raw windows float32 [B, seq_len, channels] -> knee angle in degrees [B, pred_len]."""


class BackendUnavailable(ModelArtifactError):
    """The runtime asked for is not installed, or cannot run this variant."""


class OpenVINOBackend:
    """One compiled OpenVINO model; one infer request per calling thread (a request is not thread-safe)."""

    def __init__(self, path, variant: str, threads: int, workers: int):
        try:
            import openvino as ov
        except ImportError:
            raise BackendUnavailable(OPENVINO_MISSING) from None
        core = ov.Core()
        if variant == "bf16" and "BF16" not in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
            raise BackendUnavailable(f"{path}: variant bf16 needs a CPU with bfloat16 support (AVX512-BF16 or AMX); this one has none")
        # One stream per engine worker, each on its share of the threads, as onnxruntime's sessions run.
        config = {"INFERENCE_NUM_THREADS": threads * workers, "NUM_STREAMS": workers,
                  "INFERENCE_PRECISION_HINT": OPENVINO_PRECISION[variant]}
        try:
            self.compiled = core.compile_model(core.read_model(str(path)), "CPU", config)
        except RuntimeError as error:  # OpenVINO reports every conversion failure as RuntimeError
            raise ModelArtifactError(f"{path}: OpenVINO cannot compile the graph: {error}") from None
        self._local = threading.local()

    def run(self, windows: np.ndarray) -> np.ndarray:
        request = getattr(self._local, "request", None)
        if request is None:
            request = self._local.request = self.compiled.create_infer_request()
        return request.infer({0: windows})[0].copy()  # the request reuses its output buffer


def open_backend(runtime: str, model: LoadedModel, variant: str, threads: int = 1, workers: int = 1) -> Backend:
    """The backend that serves `model` (already verified, opened on onnxruntime) as `variant`."""
    if runtime == "onnxruntime":
        if variant == "bf16":
            raise BackendUnavailable(f"{model.path}: variant bf16 is served by --runtime openvino only (onnxruntime's "
                                     "CPU kernels have no bfloat16 MatMul)")
        return OnnxRuntimeBackend(model.session)
    if runtime == "openvino":
        check_export_parity(model, runtime, variant)
        return OpenVINOBackend(model.path, variant, threads, workers)
    raise BackendUnavailable(f"unknown runtime {runtime!r}; known: {', '.join(RUNTIMES)}")


def check_export_parity(model: LoadedModel, runtime: str, variant: str) -> None:
    """The export's record for this runtime and variant (manifest `parity.runtimes`): refuse one that
    failed its bound; serve one that was never checked, saying so."""
    records = [r for r in model.manifest.parity.runtimes or [] if (r.runtime, r.variant) == (runtime, variant)]
    if not records:
        log.warning("%s version %s: %s %s was not checked at export (export with the openvino extra installed to "
                    "record its parity)", model.name, model.version, runtime, variant)
    elif not records[0].passed:
        r = records[0]
        bound = f"worst MAE delta {r.worst_mae_delta_deg} deg > bound {r.mae_delta_bound_deg}" if r.worst_mae_delta_deg is not None \
            else f"max |diff| {r.max_abs_diff_deg} deg > tolerance {r.tolerance_deg}"
        raise BackendUnavailable(f"{model.path.parent / 'manifest.json'}: {runtime} {variant} failed its parity check at export ({bound})")
