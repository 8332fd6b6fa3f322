"""onnxruntime sessions as the server opens them: options from a model's serving config, and the backend.

Apart from service.backends so that the probation process (service.probation_process) opens its own
session importing onnxruntime and numpy alone, some 20 MB less per model than the server's modules.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort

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
