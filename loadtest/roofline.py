"""The floor under `kneecast bench`'s figures: FLOPs per window counted from the ONNX graph, and the time
the runtimes that serve the model need for its matrix products alone, at its own shapes.

FLOPs: 2*M*N*K for every MatMul and Gemm, 2*out*C_in*k for every Conv, after onnx shape inference at
batch 1 (the matrix products are >99% of the work in these models). Floor: a graph holding exactly the
model's matrix products as independent GEMMs at their batch-1 shapes (a Conv as its im2col GEMM; weights
constant, activation x activation products on inputs), timed best of a few runs on `threads` threads,
so everything else the model computes (softmax, norms, activations, quantize/dequantize) is left out:
fp32 MatMul and u8s8 QLinearMatMul in onnxruntime (MLAS: AVX-512 / VNNI / AMX where present), bf16 in
OpenVINO where the CPU has bfloat16. Small GEMMs run far below a large one's rate, which is why one
large GEMM's peak (`gemm_peaks`, kept for scale) understates the floor. For a small model (the bundled
one: 36 products of a few MFLOP each) the graph's per-node cost weighs as much as the arithmetic, and a
runtime that fuses the model's nodes can run below this floor: it bounds the paper preset, whose
products are large.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

GEMM_SHAPE = (512, 1024, 1024)  # M, K, N: 1.07 GFLOP, large enough to reach the kernels' steady state
FLOOR_REPEATS = 10  # timed runs of a GEMM graph; the best counts
# What each precision's floor is timed with.
FLOOR_KERNELS = {"fp32": "onnxruntime fp32 MatMul", "int8": "onnxruntime u8s8 QLinearMatMul", "bf16": "OpenVINO MatMul in bf16"}


def matrix_products(path: str | Path) -> list[tuple[int, int, int, int, bool]]:
    """Every MatMul, Gemm and Conv of one window (batch 1) through the graph at `path`, as a GEMM
    (batch, M, K, N, weight): `batch` independent [M, K] x [K, N] products, `weight` when the right-hand
    side is a constant (an initializer), not an activation (attention's scores and values)."""
    import onnx
    from onnx import shape_inference

    model = onnx.load(str(path))
    for dim in model.graph.input[0].type.tensor_type.shape.dim[:1]:
        dim.ClearField("dim_param")
        dim.dim_value = 1
    model = shape_inference.infer_shapes(model, data_prop=True)
    shapes = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
              for v in (*model.graph.value_info, *model.graph.input, *model.graph.output)}
    constants = {i.name for i in model.graph.initializer}
    shapes.update({i.name: list(i.dims) for i in model.graph.initializer})
    products = []
    for node in model.graph.node:
        if node.op_type in ("MatMul", "Gemm"):
            a, b = shapes.get(node.input[0]), shapes.get(node.input[1])
            out = shapes.get(node.output[0])
            if not (a and b and out) or 0 in a + b + out:
                raise ValueError(f"{path}: no static shape for {node.op_type} {node.name!r}")
            transposed = node.op_type == "Gemm" and any(at.name == "transA" and at.i for at in node.attribute)
            k = a[-2] if transposed else a[-1]
            n = out[-1] if len(b) > 1 else 1
            batch = int(np.prod(b[:-2])) if len(b) > 2 else 1
            products.append((batch, int(np.prod(out)) // (n * batch), k, n, node.input[1] in constants))
        elif node.op_type == "Conv":
            w, out = shapes.get(node.input[1]), shapes.get(node.output[0])
            if not (w and out):
                raise ValueError(f"{path}: no static shape for Conv {node.name!r}")
            products.append((1, int(np.prod(out)) // out[1], int(np.prod(w[1:])), out[1], node.input[1] in constants))
    return products


def flops_per_window(path: str | Path) -> float:
    """Multiply-add FLOPs of one window (batch 1) through the graph at `path`."""
    return sum(2.0 * batch * m * k * n for batch, m, k, n, _ in matrix_products(path))



def _gemm_graph(tmp: Path, precision: str, products: list[tuple[int, int, int, int, bool]],
                name: str) -> tuple[Path, dict[str, np.ndarray]]:
    """A graph of independent GEMMs, one per (batch, M, K, N, weight) of `products`: fp32 MatMul (run as
    bf16 by OpenVINO), or u8 activations x s8 right-hand sides with static scales (QLinearMatMul); and
    the inputs to run it on. Every product has a right-hand side of its own, so that no optimizer merges
    two of one shape; a constant one when `weight` (prepacked, as the model's weights are)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    quantized = precision == "int8"

    def data(shape: list[int], signed: bool = False) -> np.ndarray:
        if not quantized:
            return rng.standard_normal(shape).astype(np.float32)
        return rng.integers(-127, 127, shape, dtype=np.int8) if signed else rng.integers(0, 255, shape, dtype=np.uint8)

    def dims(batch: int, rows: int, cols: int) -> list[int]:
        return [batch, rows, cols] if batch > 1 else [rows, cols]

    inputs, feeds, inits, nodes, outputs = [], {}, [], [], []
    if quantized:
        scalar = lambda key, value, dtype: numpy_helper.from_array(np.array(value, dtype), key)  # noqa: E731
        inits += [scalar("sx", 0.02, np.float32), scalar("zx", 128, np.uint8), scalar("sw", 0.01, np.float32),
                  scalar("zw", 0, np.int8), scalar("sy", 0.5, np.float32), scalar("zy", 128, np.uint8)]
    for i, (batch, m, k, n, weight) in enumerate(products):
        x = f"x_{batch}_{m}_{k}"
        if x not in feeds:
            feeds[x] = data(dims(batch, m, k))
            inputs.append(helper.make_tensor_value_info(x, TensorProto.UINT8 if quantized else TensorProto.FLOAT, dims(batch, m, k)))
        w = f"w{i}"
        if weight:
            inits.append(numpy_helper.from_array(data(dims(batch, k, n), signed=True), w))
        else:
            feeds[w] = data(dims(batch, k, n), signed=True)
            inputs.append(helper.make_tensor_value_info(w, TensorProto.INT8 if quantized else TensorProto.FLOAT, dims(batch, k, n)))
        nodes.append(helper.make_node("QLinearMatMul", [x, "sx", "zx", w, "sw", "zw", "sy", "zy"], [f"y{i}"]) if quantized
                     else helper.make_node("MatMul", [x, w], [f"y{i}"]))
        outputs.append(helper.make_tensor_value_info(f"y{i}", TensorProto.UINT8 if quantized else TensorProto.FLOAT,
                                                     dims(batch, m, n)))
    graph = helper.make_graph(nodes, f"{name}_{precision}", inputs, outputs, inits)
    path = tmp / f"{name}_{precision}.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(path))
    return path, feeds


def _best_seconds(run, repeats: int) -> float:
    run()
    return min(_timed(run) for _ in range(repeats))


def _timed(run) -> float:
    t0 = time.perf_counter()
    run()
    return time.perf_counter() - t0


def gemm_seconds(tmp: Path, products: list[tuple[int, int, int, int, bool]], threads: int, name: str,
                 precisions: tuple[str, ...] = tuple(FLOOR_KERNELS), repeats: int = FLOOR_REPEATS) -> dict[str, float]:
    """Seconds (best of `repeats`) `products` take as one graph on `threads` threads, per precision of
    `precisions` this machine runs (bf16 only with OpenVINO on a CPU with bfloat16)."""
    import onnxruntime as ort

    from kneecast.loadtest.model_timing import session_options

    seconds = {}
    for precision in [p for p in precisions if p in ("fp32", "int8")]:
        path, feeds = _gemm_graph(tmp, precision, products, name)
        session = ort.InferenceSession(str(path), session_options(threads, "all"), providers=["CPUExecutionProvider"])
        seconds[precision] = _best_seconds(lambda s=session, f=feeds: s.run(None, f), repeats)
    if "bf16" not in precisions:
        return seconds
    try:
        import openvino as ov
    except ImportError:
        return seconds
    core = ov.Core()
    if "BF16" in core.get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        path, feeds = _gemm_graph(tmp, "fp32", products, f"{name}_ov")
        compiled = core.compile_model(core.read_model(str(path)), "CPU",
                                      {"INFERENCE_NUM_THREADS": threads, "NUM_STREAMS": 1, "INFERENCE_PRECISION_HINT": "bf16"})
        request = compiled.create_infer_request()
        # Shared buffers: the model has one output to copy, this graph one per product.
        seconds["bf16"] = _best_seconds(lambda: request.infer(feeds, share_inputs=True, share_outputs=True), repeats)
    return seconds


def gemm_peaks(tmp: Path, threads: int, repeats: int = FLOOR_REPEATS) -> dict[str, float]:
    """FLOP/s of one large GEMM (GEMM_SHAPE, best of `repeats`) per precision this machine can run: the
    kernels' steady state, for scale."""
    m, k, n = GEMM_SHAPE
    seconds = gemm_seconds(tmp, [(1, m, k, n, True)], threads, "peak", repeats=repeats)
    return {precision: 2.0 * m * k * n / s for precision, s in seconds.items()}


def floors_ms(tmp: Path, path: Path, threads: int, precisions: tuple[str, ...], repeats: int = FLOOR_REPEATS) -> dict[str, float]:
    """The floor of the model at `path` per precision: ms its matrix products alone take, at its shapes."""
    seconds = gemm_seconds(tmp, matrix_products(path), threads, f"floor_{path.stem}", precisions, repeats)
    return {precision: s * 1e3 for precision, s in seconds.items()}
