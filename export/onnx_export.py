"""Checkpoint -> self-contained ONNX graph: raw sensor units in, knee angle in degrees out.

The zoo models work on normalised windows; a client should not need the training statistics. So the
exported graph is `RawUnitsModel`: z-normalisation, the model (which builds its own decoder input from
the window) and de-normalisation of the target, with a dynamic batch axis.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from kneecast.gait.windows import Normalizer

INPUT_NAME = "window"
OUTPUT_NAME = "knee_angle_deg"
BATCH_DIM = "batch"
DEFAULT_OPSET = 18
EXPORTERS = ("dynamo", "torchscript")


class RawUnitsModel(nn.Module):
    """Raw window [B, seq_len, C] (mV, deg, g, rad/s) -> knee angle [B, pred_len] in degrees."""

    def __init__(self, model: nn.Module, normalizer: Normalizer, target_index: int):
        super().__init__()
        self.model = model
        self.register_buffer("mean", torch.tensor(normalizer.mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(normalizer.std, dtype=torch.float32))
        self.target_index = target_index

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        x = (window - self.mean) / self.std  # [B, seq_len, C], normalised as in training
        y = self.model(x)  # [B, pred_len], normalised target
        return y * self.std[self.target_index] + self.mean[self.target_index]  # degrees


def export_onnx(
    module: nn.Module, path: str | Path, seq_len: int, n_channels: int, opset: int = DEFAULT_OPSET, exporter: str = "dynamo"
) -> dict:
    """Write `module` (a RawUnitsModel) to one ONNX file with a dynamic batch axis and check it.

    Returns what the manifest records about the exporter. `dynamo` is torch.export + onnxscript (the
    maintained path); `torchscript` is the legacy tracer, kept for graphs torch.export cannot take."""
    if exporter not in EXPORTERS:
        raise ValueError(f"unknown exporter {exporter!r}; known: {', '.join(EXPORTERS)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = module.eval()
    example = (torch.randn(2, seq_len, n_channels, generator=torch.Generator().manual_seed(0)),)
    common = dict(input_names=[INPUT_NAME], output_names=[OUTPUT_NAME], opset_version=opset, external_data=False)
    # Exporter chatter (progress lines, deprecations, tracer warnings) is not actionable here; a failure still raises.
    with torch.no_grad(), warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        if exporter == "dynamo":
            torch.onnx.export(
                module, example, str(path), dynamo=True, verbose=False,
                dynamic_shapes={"window": {0: torch.export.Dim(BATCH_DIM)}}, **common,
            )
        else:
            torch.onnx.export(
                module, example, str(path), dynamo=False,
                dynamic_axes={INPUT_NAME: {0: BATCH_DIM}, OUTPUT_NAME: {0: BATCH_DIM}}, **common,
            )
    graph = strip_provenance(onnx.load(str(path)))
    onnx.save(graph, str(path))
    onnx.checker.check_model(graph, full_check=True)
    opsets = {o.domain or "ai.onnx": o.version for o in graph.opset_import}
    return {
        "exporter": exporter,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "ir_version": graph.ir_version,
        "opset": opsets.get("ai.onnx", opset),
        "checker": "passed",
    }


def strip_provenance(model: onnx.ModelProto) -> onnx.ModelProto:
    """Drop the exporter's per-node stack traces and module paths (absolute file paths and line numbers:
    a sixth of the file, and they change the bytes whenever any source line moves) so that the same
    weights always give the same file."""

    def clean(graph: onnx.GraphProto) -> None:
        del graph.metadata_props[:]
        for node in graph.node:
            del node.metadata_props[:]
            node.doc_string = ""
            for attribute in node.attribute:
                if attribute.type == onnx.AttributeProto.GRAPH:
                    clean(attribute.g)
                for sub in attribute.graphs:
                    clean(sub)

    clean(model.graph)
    for function in model.functions:
        for node in function.node:
            del node.metadata_props[:]
    del model.metadata_props[:]
    return model


def eager_forecast(model: nn.Module, normalizer: Normalizer, target_index: int, windows: np.ndarray, batch: int = 256) -> np.ndarray:
    """The PyTorch reference: normalise in numpy, run the module eagerly, de-normalise (degrees)."""
    out = []
    with torch.no_grad():
        for start in range(0, len(windows), batch):
            x = torch.from_numpy(normalizer.apply(windows[start : start + batch]))
            y = model(x).numpy().astype(np.float64)
            out.append(normalizer.invert_target(y, target_index))
    return np.concatenate(out).astype(np.float32)


def onnx_forecast(session, windows: np.ndarray, batch: int = 256) -> np.ndarray:
    """Run an onnxruntime session (or any service backend: `run(windows)`) over `windows` in batches (degrees)."""
    if hasattr(session, "get_inputs"):
        name = session.get_inputs()[0].name
        run = lambda x: session.run(None, {name: x})[0]  # noqa: E731
    else:
        run = session.run
    return np.concatenate([run(np.ascontiguousarray(windows[s : s + batch], np.float32)) for s in range(0, len(windows), batch)])
