"""The floor under `kneecast bench`'s figures: FLOPs per window counted from the ONNX graph, and this
machine's GEMM peaks measured with the runtimes that serve the model.

FLOPs: 2*M*N*K for every MatMul and Gemm, 2*out*C_in*k for every Conv, after onnx shape inference at
batch 1 (the matrix products are >99% of the work in these models; softmax, norms and activations are
left out, so the floor is a lower bound). Peaks: a large square-ish GEMM on `threads` threads, its best
of a few runs: fp32 and u8s8 int8 in onnxruntime (MLAS: AVX-512 / VNNI / AMX where present), bf16 in
OpenVINO where the CPU has bfloat16. floor_ms = FLOPs / peak of the row's precision.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

GEMM_SHAPE = (512, 1024, 1024)  # M, K, N: 1.07 GFLOP, large enough to reach the kernels' steady state


def flops_per_window(path: str | Path) -> float:
    """Multiply-add FLOPs of one window (batch 1) through the graph at `path`."""
    import onnx
    from onnx import shape_inference

    model = onnx.load(str(path))
    for dim in model.graph.input[0].type.tensor_type.shape.dim[:1]:
        dim.ClearField("dim_param")
        dim.dim_value = 1
    model = shape_inference.infer_shapes(model, data_prop=True)
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in (*model.graph.value_info, *model.graph.input, *model.graph.output)}
    shapes.update({i.name: list(i.dims) for i in model.graph.initializer})
    total = 0.0
    for node in model.graph.node:
        if node.op_type in ("MatMul", "Gemm"):
            a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
            out = shapes.get(node.output[0])
            if not (a and b and out) or 0 in a + b + out:
                raise ValueError(f"{path}: no static shape for {node.op_type} {node.name!r}")
            transposed = node.op_type == "Gemm" and any(at.name == "transA" and at.i for at in node.attribute)
            k = a[-2] if transposed else a[-1]
            total += 2.0 * float(np.prod(out)) * k
        elif node.op_type == "Conv":
            w, out = shapes.get(node.input[1]), shapes.get(node.output[0])
            if not (w and out):
                raise ValueError(f"{path}: no static shape for Conv {node.name!r}")
            total += 2.0 * float(np.prod(out)) * float(np.prod(w[1:]))
    return total


def _gemm_graph(tmp: Path, precision: str) -> Path:
    """One-node graph: fp32 MatMul, or u8 activations x s8 weights with static scales (QLinearMatMul)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    m, k, n = GEMM_SHAPE
    rng = np.random.default_rng(0)
    if precision == "fp32":
        weight = numpy_helper.from_array(rng.standard_normal((k, n)).astype(np.float32), "w")
        nodes = [helper.make_node("MatMul", ["x", "w"], ["y"])]
        inputs, outputs, inits = [helper.make_tensor_value_info("x", TensorProto.FLOAT, [m, k])], \
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, [m, n])], [weight]
    else:
        scalar = lambda name, value, dtype: numpy_helper.from_array(np.array(value, dtype), name)  # noqa: E731
        inits = [numpy_helper.from_array(rng.integers(-127, 127, (k, n), dtype=np.int8), "w"),
                 scalar("sx", 0.02, np.float32), scalar("zx", 128, np.uint8), scalar("sw", 0.01, np.float32),
                 scalar("zw", 0, np.int8), scalar("sy", 0.5, np.float32), scalar("zy", 128, np.uint8)]
        nodes = [helper.make_node("QLinearMatMul", ["x", "sx", "zx", "w", "sw", "zw", "sy", "zy"], ["y"])]
        inputs, outputs = [helper.make_tensor_value_info("x", TensorProto.UINT8, [m, k])], \
            [helper.make_tensor_value_info("y", TensorProto.UINT8, [m, n])]
    graph = helper.make_graph(nodes, f"gemm_{precision}", inputs, outputs, inits)
    path = tmp / f"gemm_{precision}.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))
    return path


def _best_rate(run, x, repeats: int) -> float:
    run(x)
    best = min(_timed(run, x) for _ in range(repeats))
    m, k, n = GEMM_SHAPE
    return 2.0 * m * k * n / best


def _timed(run, x) -> float:
    t0 = time.perf_counter()
    run(x)
    return time.perf_counter() - t0


def gemm_peaks(tmp: Path, threads: int, repeats: int = 10) -> dict[str, float]:
    """Measured GEMM throughput (FLOP/s, best of `repeats`) per precision this machine can run."""
    import onnxruntime as ort

    from kneecast.loadtest.model_timing import session_options

    m, k, _ = GEMM_SHAPE
    rng = np.random.default_rng(1)
    inputs = {"fp32": rng.standard_normal((m, k)).astype(np.float32), "int8": rng.integers(0, 255, (m, k), dtype=np.uint8)}
    peaks = {}
    for precision, x in inputs.items():
        session = ort.InferenceSession(str(_gemm_graph(tmp, precision)), session_options(threads, "all"))
        peaks[precision] = _best_rate(lambda w, s=session: s.run(None, {"x": w}), x, repeats)
    try:
        import openvino as ov
    except ImportError:
        return peaks
    core = ov.Core()
    if "BF16" in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        compiled = core.compile_model(core.read_model(str(_gemm_graph(tmp, "fp32"))), "CPU",
                                      {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "INFERENCE_PRECISION_HINT": "bf16"})
        request = compiled.create_infer_request()
        peaks["bf16"] = _best_rate(lambda w: request.infer({0: w}), inputs["fp32"], repeats)
    return peaks
