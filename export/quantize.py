"""INT8 variants of an exported fp32 graph, and how much accuracy they give up.

`static` (the default): weights int8 per output channel, activations uint8 with ranges calibrated once
on training windows (QDQ format), so a window's forecast does not depend on what else is in its batch.
`dynamic` quantizes activations with a scale computed over the WHOLE input tensor at run time: no
calibration, but one window's forecast moves with its batch neighbours (measured: up to ~1 deg on the
bundled model), which cross-session batching in the service would turn into noise.

Why these choices (docs/performance.md, "int8 that pays"; measured with `kneecast bench --int8-sweep`):
- uint8 activations: onnxruntime fuses QDQ pairs around a MatMul into its int8 kernel (QLinearMatMul,
  u8s8 on VNNI/AMX) only for uint8 activations when the weights are per-channel; with int8 activations
  half the MatMuls stayed fp32 behind a DequantizeLinear of their weights, re-run every call, which made
  the previous s8s8 int8 slower than fp32.
- some MatMuls stay fp32 (`KEEP_FP32`), each for a measured accuracy reason: the first and last layers
  (the embedding convolutions on raw signals, the 1-wide output head), MatMuls fed by a Concat (DCF's
  output projection reads [softmax weights ~1/d ; values] under one activation scale, which crushes the
  weights) and the attention products of two activations (both operands re-quantized per call).
"""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_dynamic, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

METHODS = ("dynamic", "static")
# Ops whose int8 kernels pay off here; normalisation, softmax and the raw-unit arithmetic stay fp32.
QUANTIZED_OPS = ["MatMul", "Gemm", "Conv"]
# Rules that keep a quantizable node in fp32 (see the module docstring).
KEEP_FP32 = ("embeddings_and_head", "concat_input", "activation_product")
QUANT_TYPES = {"uint8": QuantType.QUInt8, "int8": QuantType.QInt8}


@dataclass(frozen=True)
class StaticOptions:
    """One point of the static-quantization design space; the defaults are what `static` ships."""

    activation_type: str = "uint8"
    per_channel: bool = True
    keep_fp32: tuple[str, ...] = KEEP_FP32

    def __post_init__(self):
        if self.activation_type not in QUANT_TYPES:
            raise ValueError(f"activation_type must be one of {sorted(QUANT_TYPES)}, got {self.activation_type!r}")
        unknown = sorted(set(self.keep_fp32) - set(KEEP_FP32))
        if unknown:
            raise ValueError(f"unknown keep_fp32 rule(s) {unknown}; known: {', '.join(KEEP_FP32)}")


class WindowReader(CalibrationDataReader):
    """Feeds calibration windows to the static quantizer, a batch at a time."""

    def __init__(self, input_name: str, windows: np.ndarray, batch: int = 32):
        self.batches = iter([{input_name: np.ascontiguousarray(windows[s : s + batch], np.float32)} for s in range(0, len(windows), batch)])

    def get_next(self):
        return next(self.batches, None)


def fp32_nodes(model: onnx.ModelProto, rules: tuple[str, ...]) -> dict[str, list[str]]:
    """The quantizable nodes each rule keeps in fp32, by node name (rule -> names, graph order)."""
    constants = {i.name for i in model.graph.initializer}
    producer = {out: node for node in model.graph.node for out in node.output}
    candidates = [n for n in model.graph.node if n.op_type in QUANTIZED_OPS]

    def fed_by_concat(node) -> bool:
        source = producer.get(node.input[0])
        return source is not None and source.op_type == "Concat"

    chosen = {
        "embeddings_and_head": list(dict.fromkeys([n.name for n in candidates if n.op_type == "Conv"] + [n.name for n in candidates[-1:]])),
        "concat_input": [n.name for n in candidates if n.op_type == "MatMul" and fed_by_concat(n)],
        "activation_product": [n.name for n in candidates if n.op_type == "MatMul" and n.input[1] not in constants],
    }
    return {rule: chosen[rule] for rule in rules}


def quantize_int8(fp32_path: str | Path, int8_path: str | Path, method: str = "static", calibration: np.ndarray | None = None,
                  options: StaticOptions = StaticOptions()) -> dict:
    """Write the int8 variant of `fp32_path`; returns what the manifest records about it."""
    if method not in METHODS:
        raise ValueError(f"unknown quantization method {method!r}; known: {', '.join(METHODS)}")
    if method == "static" and (calibration is None or len(calibration) == 0):
        raise ValueError("static quantization needs calibration windows")
    info = {"method": method, "weight_type": "int8", "op_types": QUANTIZED_OPS, "onnxruntime": ort.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        if method == "dynamic":
            quantize_dynamic(prepared, int8_path, weight_type=QuantType.QInt8, op_types_to_quantize=QUANTIZED_OPS)
            return info
        kept = fp32_nodes(onnx.load(str(prepared)), options.keep_fp32)
        input_name = ort.InferenceSession(str(prepared), providers=["CPUExecutionProvider"]).get_inputs()[0].name
        quantize_static(
            prepared, int8_path, WindowReader(input_name, calibration), quant_format=QuantFormat.QDQ,
            activation_type=QUANT_TYPES[options.activation_type], weight_type=QuantType.QInt8,
            op_types_to_quantize=QUANTIZED_OPS, per_channel=options.per_channel,
            nodes_to_exclude=sorted({name for names in kept.values() for name in names}),
        )
    info.update(asdict(options), format="QDQ", calibration_windows=int(len(calibration)), keep_fp32=kept)
    return info


def mae_per_step(forecast: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Mean absolute error of each output step, degrees [pred_len]."""
    return np.abs(forecast.astype(np.float64) - truth).mean(axis=0)


def accuracy_delta(fp32: np.ndarray, int8: np.ndarray, truth: np.ndarray, horizons_ms: list[float], report_ms: list[int]) -> dict:
    """MAE of fp32 and int8 forecasts against the truth at each reported horizon, and their difference.

    Positive delta = int8 is worse. Also the largest |int8 - fp32| disagreement over every step."""
    step_ms = np.asarray(horizons_ms)
    fp32_mae, int8_mae = mae_per_step(fp32, truth), mae_per_step(int8, truth)
    per_horizon = {}
    for h in report_ms:
        k = int(np.argmin(np.abs(step_ms - h)))
        per_horizon[str(h)] = {
            "mae_fp32_deg": round(float(fp32_mae[k]), 6),
            "mae_int8_deg": round(float(int8_mae[k]), 6),
            "mae_delta_deg": round(float(int8_mae[k] - fp32_mae[k]), 6),
        }
    return {
        "windows": int(len(truth)),
        "per_horizon_ms": per_horizon,
        "mae_delta_mean_over_steps_deg": round(float((int8_mae - fp32_mae).mean()), 6),
        "max_abs_diff_vs_fp32_deg": round(float(np.abs(int8.astype(np.float64) - fp32).max()), 6),
    }
