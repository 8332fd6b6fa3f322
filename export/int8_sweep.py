"""The accuracy half of the int8 sweep: every static option (and OpenVINO's bf16 and int8) on the bundled
model's own test split, against its fp32 graph. The speed half is `kneecast bench --int8-sweep`.

    python -m kneecast.export.int8_sweep --model models/focalgatednet/1 --out reports/int8-sweep

The test split is rebuilt from the manifest's recipe (the fixed-seed synthetic benchmark, as the export
saw it): the same evaluation and calibration windows `kneecast model` used. Each row: the MAE delta at
each reported horizon (int8 MAE - fp32 MAE against the true future, degrees), the largest |int8 - fp32|,
and whether a window's forecast is the same alone as in a batch of 64.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from kneecast.export.artifact import MAE_DELTA_BOUND_DEG, windows_from_dataset
from kneecast.export.onnx_export import onnx_forecast
from kneecast.export.quantize import KEEP_FP32, StaticOptions, accuracy_delta, quantize_int8

SHIPPED = "u8s8 per-channel, fp32: all three rules (the export's static)"
OPTIONS = {
    "s8s8 per-channel, all quantized (the previous export)": StaticOptions("int8", True, ()),
    "s8s8 per-tensor, all quantized": StaticOptions("int8", False, ()),
    "u8s8 per-tensor, all quantized": StaticOptions("uint8", False, ()),
    "u8s8 per-channel, all quantized": StaticOptions("uint8", True, ()),
    **{f"u8s8 per-channel, fp32: {rule}": StaticOptions(keep_fp32=(rule,)) for rule in KEEP_FP32},
    "u8s8 per-channel, fp32: embeddings_and_head, concat_input": StaticOptions(keep_fp32=("embeddings_and_head", "concat_input")),
    "u8s8 per-tensor, fp32: all three rules": StaticOptions(per_channel=False),
    SHIPPED: StaticOptions(),
}


def recipe_windows(folder: Path):
    """The bundled recipe's evaluation and calibration windows, rebuilt from its manifest."""
    from kneecast.export.bundled import Recipe
    from kneecast.gait.windows import WindowSpec
    from kneecast.training.config import DataConfig
    from kneecast.training.data import build_dataset, load_trials

    manifest = json.loads((folder / "manifest.json").read_text())
    fields = set(Recipe.__dataclass_fields__)
    recipe = Recipe(**{k: v for k, v in (manifest.get("recipe") or {}).items() if k in fields})
    data = DataConfig(data=(recipe.data,), subjects=recipe.subjects, minutes=recipe.minutes, data_seed=recipe.data_seed,
                      protocol=recipe.protocol, train_stride=recipe.train_stride, eval_stride=recipe.eval_stride)
    spec = WindowSpec(seq_len=manifest["seq_len"], label_len=manifest["label_len"], pred_len=manifest["pred_len"])
    return manifest, windows_from_dataset(build_dataset(load_trials(data), spec, data))


def sweep(folder: Path, out: Path) -> list[dict]:
    from kneecast.loadtest.model_timing import ort_runner
    from kneecast.training.evaluate import fitting_horizons

    manifest, windows = recipe_windows(folder)
    fp32_path = folder / manifest["files"]["fp32"]["path"]
    horizons = manifest["horizons_ms"]
    report = fitting_horizons(manifest["pred_len"], manifest["sample_rate_hz"])

    fp32 = onnx_forecast(SimpleNamespace(run=ort_runner(fp32_path, 2, "fp32")), windows.eval_windows)
    rows = []

    def measure(name: str, run) -> None:
        forecast = onnx_forecast(SimpleNamespace(run=run), windows.eval_windows)  # anything with run(windows)
        accuracy = accuracy_delta(fp32, forecast, windows.eval_future_deg, horizons, report)
        x = windows.eval_windows[:64]
        alone = np.concatenate([run(x[i : i + 1]) for i in range(len(x))])
        per_horizon = {h: v["mae_delta_deg"] for h, v in accuracy["per_horizon_ms"].items()}
        rows.append({"option": name, "mae_delta_per_horizon_deg": per_horizon, "worst_mae_delta_deg": max(per_horizon.values()),
                     "mae_delta_mean_over_steps_deg": accuracy["mae_delta_mean_over_steps_deg"],
                     "max_abs_diff_vs_fp32_deg": accuracy["max_abs_diff_vs_fp32_deg"],
                     "batch_neighbour_max_diff_deg": float(np.abs(alone - run(x)).max())})
        print(f"{name}: worst MAE delta {rows[-1]['worst_mae_delta_deg']:+.4f} deg", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, options) in enumerate(OPTIONS.items()):
            path = Path(tmp) / f"int8.{i}.onnx"
            quantize_int8(fp32_path, path, "static", windows.calibration, options)
            measure(f"onnxruntime static int8, {name}", ort_runner(path, 2, "int8"))
        dynamic = Path(tmp) / "dynamic.onnx"
        quantize_int8(fp32_path, dynamic, "dynamic")
        measure("onnxruntime dynamic int8 (batch-dependent)", ort_runner(dynamic, 2, "int8"))
        try:
            from kneecast.loadtest.model_timing import openvino_runner

            shipped = Path(tmp) / "int8.shipped.onnx"
            quantize_int8(fp32_path, shipped, "static", windows.calibration)
            measure("openvino bf16 (the fp32 file)", openvino_runner(fp32_path, "bf16", 2))
            measure("openvino int8 (the export's static file)", openvino_runner(shipped, "int8", 2))
        except ImportError:
            print("openvino is not installed: its rows are left out")
    out.mkdir(parents=True, exist_ok=True)
    (out / "int8_sweep.json").write_text(json.dumps({"model": str(folder), "windows": int(len(windows.eval_windows)),
                                                     "split": windows.split, "rows": rows}, indent=1) + "\n")
    hs = list(rows[0]["mae_delta_per_horizon_deg"])
    lines = [f"MAE delta per horizon (int8 - fp32, deg) on {len(windows.eval_windows)} {windows.split} windows of {folder}; "
             f"goal <= {MAE_DELTA_BOUND_DEG} deg at every horizon.", "",
             "| option | " + " | ".join(f"{h} ms" for h in hs) + " | worst | max abs diff | batch-neighbour diff |",
             "|---|" + "---:|" * (len(hs) + 3)]
    for r in rows:
        lines.append(f"| {r['option']} | " + " | ".join(f"{r['mae_delta_per_horizon_deg'][h]:+.3f}" for h in hs)
                     + f" | {r['worst_mae_delta_deg']:+.3f} | {r['max_abs_diff_vs_fp32_deg']:.2f} | {r['batch_neighbour_max_diff_deg']:.1e} |")
    (out / "int8_sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kneecast.export.int8_sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=Path("models/focalgatednet/1"), help="a model folder built by `kneecast model`")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    sweep(args.model, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
