"""INT8 variants of an exported fp32 graph, and how much accuracy they give up.

`static` (the default): weights and activations int8, activation ranges calibrated once on training
windows (QDQ format), so a window's forecast does not depend on what else is in its batch. `dynamic`
quantizes activations with a scale computed over the WHOLE input tensor at run time: no calibration,
but one window's forecast moves with its batch neighbours (measured: up to ~1 deg on the bundled
model), which cross-session batching in the service would turn into noise. Both use onnxruntime's int8
matrix multiply (VNNI/AMX on this CPU).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_dynamic, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

METHODS = ("dynamic", "static")
# Ops whose int8 kernels pay off here; normalisation, softmax and the raw-unit arithmetic stay fp32.
QUANTIZED_OPS = ["MatMul", "Gemm", "Conv"]


class WindowReader(CalibrationDataReader):
    """Feeds calibration windows to the static quantizer, a batch at a time."""

    def __init__(self, input_name: str, windows: np.ndarray, batch: int = 32):
        self.batches = iter([{input_name: np.ascontiguousarray(windows[s : s + batch], np.float32)} for s in range(0, len(windows), batch)])

    def get_next(self):
        return next(self.batches, None)


def quantize_int8(fp32_path: str | Path, int8_path: str | Path, method: str = "static", calibration: np.ndarray | None = None) -> dict:
    """Write the int8 variant of `fp32_path`; returns what the manifest records about it."""
    if method not in METHODS:
        raise ValueError(f"unknown quantization method {method!r}; known: {', '.join(METHODS)}")
    if method == "static" and (calibration is None or len(calibration) == 0):
        raise ValueError("static quantization needs calibration windows")
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        if method == "dynamic":
            quantize_dynamic(prepared, int8_path, weight_type=QuantType.QInt8, op_types_to_quantize=QUANTIZED_OPS)
        else:
            input_name = ort.InferenceSession(str(prepared), providers=["CPUExecutionProvider"]).get_inputs()[0].name
            quantize_static(
                prepared, int8_path, WindowReader(input_name, calibration), quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QInt8, weight_type=QuantType.QInt8, op_types_to_quantize=QUANTIZED_OPS,
                per_channel=True,
            )
    info = {"method": method, "weight_type": "int8", "op_types": QUANTIZED_OPS, "onnxruntime": ort.__version__}
    if method == "static":
        info.update(activation_type="int8", format="QDQ", calibration_windows=int(len(calibration)), per_channel=True)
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
