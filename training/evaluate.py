"""Metrics in degrees on the knee, per horizon, and batch-1 inference time.

Horizons follow the paper (1, 20, 40, 60, 80, 100 ms), as many as land on a whole output step of the
recording's clock, and always the first step: at 100 Hz they are 10, 20, 40, 60, 80 and 100 ms (1 ms
is no step there), at 200 Hz 5, 20, ... ms. Each is reported two ways: averaged over
forecast steps 1..h (the thuml convention the paper's code uses: the metric over the whole predicted
segment up to h) and at step h alone (what a controller that needs "the angle h ms from now" gets).

MAPE is a fraction, as in the paper's tables. Knee angles cross zero near full extension, where
|error| / |angle| explodes, so the denominator is guarded: max(|angle|, MAPE_FLOOR_DEG). With the
1-degree floor an error at an angle under 1 degree counts as error / 1 degree.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from kneecast.gait.windows import WindowSet

HORIZONS_MS = (1, 20, 40, 60, 80, 100)
MAPE_FLOOR_DEG = 1.0


def predict(model: torch.nn.Module, windows: WindowSet, batch_size: int = 256, device: str = "cpu",
            limit: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Normalised forecasts and true futures [N, pred_len] over `windows` (an evenly spaced subset of
    `limit` windows when given)."""
    indices = np.arange(len(windows))
    if limit is not None and limit < len(indices):
        indices = np.linspace(0, len(windows) - 1, limit).round().astype(int)
    model.eval()
    preds, trues = [], []
    with torch.inference_mode():
        for start in range(0, len(indices), batch_size):
            x, y = windows.batch(indices[start : start + batch_size])
            preds.append(model(torch.from_numpy(x).to(device)).float().cpu().numpy())
            trues.append(y)
    return np.concatenate(preds), np.concatenate(trues)


def metrics(pred: np.ndarray, true: np.ndarray, mape_floor: float = MAPE_FLOOR_DEG) -> dict[str, float]:
    """MAE, RMSE (degrees), MAPE (fraction, guarded denominator) and R^2 (percent) over all values."""
    pred, true = np.asarray(pred, np.float64).ravel(), np.asarray(true, np.float64).ravel()
    error = pred - true
    total = ((true - true.mean()) ** 2).sum()
    return {
        "mae": float(np.abs(error).mean()),
        "rmse": float(np.sqrt((error**2).mean())),
        "mape": float((np.abs(error) / np.maximum(np.abs(true), mape_floor)).mean()),
        "r2": float(100.0 * (1.0 - (error**2).sum() / total)) if total > 0 else float("nan"),
    }


def horizon_steps(horizon_ms: float, sample_rate_hz: float) -> int:
    """The output step (1-based) that forecasts `horizon_ms` ahead; the horizon must be a whole step."""
    steps = horizon_ms * sample_rate_hz / 1000.0
    if round(steps) < 1 or not math.isclose(steps, round(steps), rel_tol=1e-6):
        raise ValueError(f"horizon {horizon_ms} ms is not a whole output step at {sample_rate_hz:g} Hz "
                         f"(one step is {1000.0 / sample_rate_hz:g} ms)")
    return int(round(steps))


def horizon_metrics(pred_deg: np.ndarray, true_deg: np.ndarray, sample_rate_hz: float,
                    horizons_ms=HORIZONS_MS) -> dict:
    """{"avg": {h: metrics over steps 1..h}, "at": {h: metrics at step h}} for every horizon that
    fits in the forecast; keys are the horizon in ms as a string (JSON-ready)."""
    out = {"avg": {}, "at": {}}
    for h in horizons_ms:
        steps = horizon_steps(h, sample_rate_hz)
        if steps > pred_deg.shape[1]:
            raise ValueError(f"horizon {h} ms is {steps} steps at {sample_rate_hz} Hz, beyond pred_len {pred_deg.shape[1]}")
        out["avg"][str(h)] = metrics(pred_deg[:, :steps], true_deg[:, :steps])
        out["at"][str(h)] = metrics(pred_deg[:, steps - 1], true_deg[:, steps - 1])
    return out


def inference_time_ms(model: torch.nn.Module, seq_len: int, n_channels: int, runs: int = 200, warmup: int = 20) -> dict:
    """Batch-1 forward time on this CPU (the threads torch is configured with): median and p90 in ms."""
    model = model.to("cpu").eval()
    x = torch.randn(1, seq_len, n_channels)
    times = []
    with torch.inference_mode():
        for i in range(warmup + runs):
            start = time.perf_counter()
            model(x)
            if i >= warmup:
                times.append((time.perf_counter() - start) * 1000.0)
    return {"median_ms": float(np.median(times)), "p90_ms": float(np.percentile(times, 90)),
            "runs": runs, "threads": torch.get_num_threads()}


def fitting_horizons(pred_len: int, sample_rate_hz: float, horizons_ms=HORIZONS_MS) -> list:
    """The horizons (ms) reported for a forecast of `pred_len` steps at `sample_rate_hz`: the first
    step's, then those of `horizons_ms` that fall on a whole step within reach."""
    first = 1000.0 / sample_rate_hz
    first = int(first) if first.is_integer() else round(first, 6)
    fitting = []
    for h in (first, *horizons_ms):
        steps = h * sample_rate_hz / 1000.0
        if 1 <= round(steps) <= pred_len and math.isclose(steps, round(steps), rel_tol=1e-6) and h not in fitting:
            fitting.append(h)
    return sorted(fitting)


def evaluate(model: torch.nn.Module, dataset, split: str = "test", horizons_ms=None, limit: int | None = None,
             device: str = "cpu") -> tuple[dict, np.ndarray, np.ndarray]:
    """Per-horizon metrics in degrees on one split of a training.data.Dataset (default horizons: the
    paper's that fit in pred_len), with the forecasts and true futures in degrees [N, pred_len]."""
    if horizons_ms is None:
        horizons_ms = fitting_horizons(dataset.spec.pred_len, dataset.schema.sample_rate_hz)
    pred, true = predict(model.to(device), getattr(dataset, split), device=device, limit=limit)
    pred_deg, true_deg = dataset.to_degrees(pred), dataset.to_degrees(true)
    return horizon_metrics(pred_deg, true_deg, dataset.schema.sample_rate_hz, horizons_ms), pred_deg, true_deg


# A model counts as worse than a floor only past float noise: an anchored model that IS the floor at
# a step (persistence at step 1) must not be flagged for a 1e-7 degree rounding difference.
WORSE_TOLERANCE_DEG = 1e-4


def against_floors(model: torch.nn.Module, dataset, split: str = "val", limit: int | None = None,
                   model_metrics: dict | None = None) -> dict:
    """MAE at step h (degrees) on `split` of the model and of both floors, and every (horizon, floor)
    where the model is worse: what `kneecast train` prints and `kneecast export` warns about. The
    default split is validation, so the check never touches the test people. `model_metrics`: the
    model's own `evaluate` metrics on that split and limit, when the caller has them already."""
    from kneecast.training.zoo import FLOORS, build

    rows = {"model": model, **{floor: build(floor, dataset.shape) for floor in FLOORS}}
    mae = {name: {h: m["mae"] for h, m in (model_metrics if name == "model" and model_metrics is not None
                                           else evaluate(m_, dataset, split, limit=limit)[0])["at"].items()}
           for name, m_ in rows.items()}
    worse = [{"horizon_ms": h, "floor": floor, "model_mae_deg": mae["model"][h], "floor_mae_deg": mae[floor][h]}
             for h in mae["model"] for floor in FLOORS if mae["model"][h] > mae[floor][h] + WORSE_TOLERANCE_DEG]
    windows = len(getattr(dataset, split)) if limit is None else min(limit, len(getattr(dataset, split)))
    return {"split": split, "windows": windows, "mae_at_deg": mae, "worse_than_floor": worse}


def floor_table(check: dict) -> str:
    """`against_floors`'s result as a few lines of text, the worse cells marked in capitals."""
    mae = check["mae_at_deg"]
    names = list(mae)
    lines = [f"{check['split']} MAE at step h (deg, {check['windows']} windows):",
             "  " + f"{'horizon':>8}" + "".join(f"{n:>19}" for n in names)]
    worse = {(w["horizon_ms"], w["floor"]) for w in check["worse_than_floor"]}
    for h in mae["model"]:
        flag = " WORSE THAN " + " AND ".join(f for f in names[1:] if (h, f) in worse) if any((h, f) in worse for f in names[1:]) else ""
        lines.append("  " + f"{h + ' ms':>8}" + "".join(f"{mae[n][h]:19.3f}" for n in names) + flag)
    return "\n".join(lines)
