"""A model repository whose only model costs (almost) nothing per window: the serving stack's own ceiling.

It copies the bundled model's manifest (same name, channels, seq_len, pred_len, horizons) and swaps its
graph for mean-over-time then one [channels, pred_len] MatMul (~8 kFLOP per window instead of 74 M), so
`kneecast loadtest` against it measures what the event loop, the slots and the engine's batch loop cost
per window when onnxruntime is nearly free: how many sessions the server holds once inference is cheap.
Usage: python -m kneecast.loadtest.null_model OUT_REPOSITORY [--models models]
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from kneecast.manifest import sha256_of


def null_graph(seq_len: int, n_channels: int, pred_len: int, opset: int) -> onnx.ModelProto:
    weight = numpy_helper.from_array(np.full((n_channels, pred_len), 1.0 / n_channels, np.float32), "weight")
    graph = helper.make_graph(
        [helper.make_node("ReduceMean", ["window", "axes"], ["mean"], keepdims=0),  # [B, N]
         helper.make_node("MatMul", ["mean", "weight"], ["knee_angle_deg"])],  # [B, pred_len]
        "null",
        [helper.make_tensor_value_info("window", TensorProto.FLOAT, ["batch", seq_len, n_channels])],
        [helper.make_tensor_value_info("knee_angle_deg", TensorProto.FLOAT, ["batch", pred_len])],
        [weight, numpy_helper.from_array(np.array([1], np.int64), "axes")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])
    model.ir_version = 10
    onnx.checker.check_model(model)
    return model


def write(out: Path, models: Path, name: str = "focalgatednet", version: int = 1) -> Path:
    source = models / name / str(version)
    manifest = json.loads((source / "manifest.json").read_text())
    folder = out / name / str(version)
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    onnx.save(null_graph(manifest["seq_len"], len(manifest["channels"]), manifest["pred_len"], manifest["opset"]), folder / "model.onnx")
    path = folder / "model.onnx"
    manifest["files"] = {"fp32": {"path": "model.onnx", "bytes": path.stat().st_size, "sha256": sha256_of(path)}}
    manifest.pop("quantization", None)
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return folder


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--models", type=Path, default=Path("models"))
    args = parser.parse_args()
    print(write(args.out, args.models))
