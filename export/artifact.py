"""One checkpoint -> one model-repository folder: model.onnx, model.int8.onnx, checkpoint.pt, manifest.json.

Nothing is written that was not checked: the fp32 graph must match PyTorch eager on real evaluation
windows within `tolerance_deg` or the export fails; the int8 variant's accuracy cost is measured on the
same windows against the true future and recorded; the manifest is the typed model the service loads
through, validated before it is written. The checkpoint beside the graphs (less its training times, so
a rebuilt model's folder is byte-identical) is what `kneecast adapt` fine-tunes for one wearer.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import onnxruntime as ort

from kneecast.export.manifest import build_manifest, without_timings, write_manifest
from kneecast.export.onnx_export import DEFAULT_OPSET, RawUnitsModel, eager_forecast, export_onnx, onnx_forecast
from kneecast.export.quantize import StaticOptions, accuracy_delta, quantize_int8
from kneecast.export.intervals import calibrate
from kneecast.training.evaluate import fitting_horizons, horizon_steps

FP32_FILE = "model.onnx"
INT8_FILE = "model.int8.onnx"
CHECKPOINT_FILE = "checkpoint.pt"
MIN_PARITY_WINDOWS = 256
PARITY_TOLERANCE_DEG = 1e-3
# The stated bound for the reduced precisions (bf16, int8) on an optional runtime: the worst MAE delta
# per reported horizon against the fp32 graph's, the accuracy goal. A variant past it is
# recorded as failed and the service refuses to serve it on that runtime.
MAE_DELTA_BOUND_DEG = 0.05


class ExportError(RuntimeError):
    """The exported graph is not faithful to the checkpoint (or cannot be checked)."""


@dataclass
class ExportWindows:
    """Raw-unit windows the export is checked on (float32 [N, seq_len, C]) and their true futures (deg)."""

    eval_windows: np.ndarray
    eval_future_deg: np.ndarray
    calibration: np.ndarray | None = None  # training windows, for static int8 calibration
    split: str = "test"
    # Validation windows and futures (never the test people's), for the forecast intervals; None: none.
    val_windows: np.ndarray | None = None
    val_future_deg: np.ndarray | None = None
    val_people: list[str] | None = None
    val_split: str = "val"  # "wearer": an adapted model's, calibrated on its wearer's held-out part (training.adapt)


def windows_from_dataset(dataset, max_eval: int = 1024, max_calibration: int = 256) -> ExportWindows:
    """Evenly spaced raw windows of a training.data.Dataset's test and validation splits (and calibration
    windows from its training split). The dataset stores normalised windows; undoing the normaliser
    recovers the raw units a client sends."""
    def raw(windows, limit):
        return raw_windows(windows, dataset.normalizer, dataset.schema.target_index, limit)

    eval_x, eval_y = raw(dataset.test, max_eval)
    calib_x, _ = raw(dataset.train, max_calibration)
    val_x, val_y = raw(dataset.val, max_eval) if len(dataset.val) else (None, None)
    return ExportWindows(eval_x, eval_y, calib_x, "test", val_x, val_y, dataset.summary.get("validation_people"))


def raw_windows(windows, normalizer, target_index: int, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """Up to `limit` evenly spaced windows of a gait.windows.WindowSet in raw units (the normaliser
    undone: what a client sends) with their true futures in degrees, both float32."""
    index = np.unique(np.linspace(0, len(windows) - 1, min(limit, len(windows))).astype(int))
    x, y = windows.batch(index)
    mean, std = (np.asarray(v, np.float32) for v in (normalizer.mean, normalizer.std))
    future = normalizer.invert_target(np.asarray(y, np.float64), target_index)
    return (x * std + mean).astype(np.float32), future.astype(np.float32)


def count_parameters(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def export_checkpoint(
    checkpoint,
    out_dir: str | Path,
    windows: ExportWindows,
    *,
    name: str | None = None,
    version: int | None = None,
    int8: bool = True,
    int8_method: str = "static",
    int8_options: StaticOptions = StaticOptions(),
    exporter: str = "dynamo",
    opset: int = DEFAULT_OPSET,
    tolerance_deg: float = PARITY_TOLERANCE_DEG,
    min_parity_windows: int = MIN_PARITY_WINDOWS,
    recipe: dict | None = None,
    preprocessing: list[dict] | None = None,
    adaptation: dict | None = None,
) -> dict:
    """Export `checkpoint` (training.checkpoint.Checkpoint) into `out_dir`; returns the manifest as written
    (JSON-ready data).

    `version` defaults to `out_dir`'s name (models/<name>/<version>/), `name` to the architecture;
    `recipe` (how to rebuild this artifact) is recorded in the manifest when given, and so are
    `preprocessing` (default: what the checkpoint's data configuration asks for) and `adaptation`
    (training.adapt)."""
    out_dir = Path(out_dir)
    if version is None:
        if not (out_dir.name.isascii() and out_dir.name.isdigit()):
            raise ExportError(f"{out_dir}: give --version or export into a numbered folder models/<name>/<version>/")
        version = int(out_dir.name)
    name = name or checkpoint.arch
    if len(windows.eval_windows) < min_parity_windows:
        raise ExportError(f"parity needs at least {min_parity_windows} evaluation windows, got {len(windows.eval_windows)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    spec, schema = checkpoint.spec, checkpoint.schema

    model = checkpoint.build_model()
    graph = RawUnitsModel(model, checkpoint.normalizer, schema.target_index)
    fp32_path = out_dir / FP32_FILE
    exporter_info = export_onnx(graph, fp32_path, spec.seq_len, schema.n_channels, opset=opset, exporter=exporter)
    exporter_info["onnxruntime"] = ort.__version__

    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    fp32_session = ort.InferenceSession(str(fp32_path), options, providers=["CPUExecutionProvider"])
    reference = eager_forecast(model, checkpoint.normalizer, schema.target_index, windows.eval_windows)
    fp32 = onnx_forecast(fp32_session, windows.eval_windows)
    diff = np.abs(fp32.astype(np.float64) - reference)
    parity = {
        "windows": int(len(diff)),
        "split": windows.split,
        "reference": "PyTorch eager (float32, normalisation in numpy)",
        "max_abs_diff_deg": float(diff.max()),
        "mean_abs_diff_deg": float(diff.mean()),
        "tolerance_deg": tolerance_deg,
    }
    if not diff.max() <= tolerance_deg:
        raise ExportError(
            f"{fp32_path}: onnxruntime differs from PyTorch by up to {diff.max():.3g} deg on {len(diff)} "
            f"{windows.split} windows (tolerance {tolerance_deg} deg)"
        )

    files = {"fp32": fp32_path}
    quantization = None
    if int8:
        int8_path = out_dir / INT8_FILE
        quantization = quantize_int8(fp32_path, int8_path, int8_method, windows.calibration, int8_options)
        int8_session = ort.InferenceSession(str(int8_path), options, providers=["CPUExecutionProvider"])
        horizons = [(k + 1) * 1000.0 / schema.sample_rate_hz for k in range(spec.pred_len)]
        report = fitting_horizons(spec.pred_len, schema.sample_rate_hz)
        quantization["accuracy"] = accuracy_delta(fp32, onnx_forecast(int8_session, windows.eval_windows),
                                                  windows.eval_future_deg, horizons, report)
        quantization["accuracy"]["split"] = windows.split
        files["int8"] = int8_path

    runtimes = openvino_parity(files, windows, reference, fp32, schema, spec, tolerance_deg)
    if runtimes:
        parity["runtimes"] = runtimes
    intervals = None
    if windows.val_windows is not None:
        steps = {str(h): horizon_steps(h, schema.sample_rate_hz) for h in fitting_horizons(spec.pred_len, schema.sample_rate_hz)}
        intervals = calibrate(onnx_forecast(fp32_session, windows.val_windows), windows.val_future_deg, fp32,
                              windows.eval_future_deg, steps, windows.val_people, windows.val_split)
    checkpoint_file = out_dir / CHECKPOINT_FILE
    replace(checkpoint, data_summary=without_timings(checkpoint.data_summary)).save(checkpoint_file)
    manifest = build_manifest(
        name=name, version=version, checkpoint=checkpoint, parameters=count_parameters(model),
        config=jsonable(asdict(model.config)) if hasattr(model, "config") else {}, files=files, folder=out_dir,
        parity=parity, exporter=exporter_info, quantization=quantization, recipe=recipe, intervals=intervals,
        checkpoint_file=checkpoint_file, preprocessing=preprocessing, adaptation=adaptation,
    )
    write_manifest(manifest, out_dir)
    return manifest.document()


def openvino_parity(files: dict, windows: ExportWindows, reference: np.ndarray, fp32: np.ndarray, schema, spec,
                    tolerance_deg: float) -> list[dict]:
    """When OpenVINO is installed: its fp32 is held to onnxruntime's tolerance against PyTorch eager, its
    bf16 and int8 to MAE_DELTA_BOUND_DEG against the fp32 graph's MAE per horizon; each is recorded with
    its bound and whether it passed (the service refuses one that failed; onnxruntime's fp32 gate still
    fails the export). Nothing when OpenVINO is not installed (the service then serves it unchecked, and says so)."""
    try:
        import openvino
    except ImportError:
        return []
    from kneecast.service.backends import OpenVINOBackend

    horizons = [(k + 1) * 1000.0 / schema.sample_rate_hz for k in range(spec.pred_len)]
    report = fitting_horizons(spec.pred_len, schema.sample_rate_hz)
    checks = [("fp32", files["fp32"])]
    if "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        checks.append(("bf16", files["fp32"]))
    if "int8" in files:
        checks.append(("int8", files["int8"]))
    records = []
    for variant, path in checks:
        backend = OpenVINOBackend(path, variant, threads=2, workers=1)
        out = onnx_forecast(backend, windows.eval_windows)
        record = {"runtime": "openvino", "version": openvino.__version__, "variant": variant}
        if variant == "fp32":
            diff = float(np.abs(out.astype(np.float64) - reference).max())
            record.update(reference="PyTorch eager", max_abs_diff_deg=diff, tolerance_deg=tolerance_deg, passed=diff <= tolerance_deg)
        else:
            accuracy = accuracy_delta(fp32, out, windows.eval_future_deg, horizons, report)
            worst = max(h["mae_delta_deg"] for h in accuracy["per_horizon_ms"].values())
            record.update(reference="onnxruntime fp32", max_abs_diff_deg=accuracy["max_abs_diff_vs_fp32_deg"],
                          worst_mae_delta_deg=worst, mae_delta_bound_deg=MAE_DELTA_BOUND_DEG, passed=worst <= MAE_DELTA_BOUND_DEG)
        records.append(record)
    return records


def jsonable(value):
    """Config dataclasses may hold tuples; JSON wants lists."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value
