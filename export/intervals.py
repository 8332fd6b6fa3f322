"""Calibrated forecast intervals: split conformal prediction of the absolute error, per output step.

Why: a controller that feeds a forecast forward needs to know how far to trust it. Export takes the
fp32 graph's absolute errors on the validation windows (validation people under `--protocol loso`,
never the test people) and, per output step and coverage c, keeps the ceil((n + 1) c)-th smallest of
the n errors: forecast +/- that half width covers a new window drawn like the validation ones with
probability at least c (Vovk et al.; Lei et al. 2018, "Distribution-free predictive inference"). The
manifest stores the half widths with what they came from, and the test windows' empirical coverage and
width beside them, so a reader sees at once how well the validation people stood for new ones.
numpy only.
"""

from __future__ import annotations

import math

import numpy as np

COVERAGES = (0.8, 0.9, 0.95)
METHOD = "split conformal, absolute error per output step"


def half_widths(abs_error_deg: np.ndarray, coverages=COVERAGES) -> dict[str, list[float]]:
    """{coverage as "0.9": half width per output step (deg)} from calibration errors [n, pred_len]."""
    n = len(abs_error_deg)
    ordered = np.sort(np.asarray(abs_error_deg, np.float64), axis=0)
    out = {}
    for c in coverages:
        k = math.ceil((n + 1) * c)
        if k > n:
            raise ValueError(f"{n} calibration windows cannot give {c:.0%} intervals: at least {math.ceil(c / (1 - c))} are needed")
        out[f"{c:g}"] = [round(float(v), 6) for v in ordered[k - 1]]
    return out


def scores(abs_error_deg: np.ndarray, widths: dict[str, list[float]], steps: dict[str, int]) -> dict:
    """Per coverage and reported horizon (`steps`: horizon in ms as a string -> 1-based output step):
    the share of windows whose absolute error is within the half width, and the interval's width."""
    errors = np.asarray(abs_error_deg, np.float64)
    coverage, width = {}, {}
    for c, half in widths.items():
        coverage[c] = {h: round(float(np.mean(errors[:, k - 1] <= half[k - 1])), 4) for h, k in steps.items()}
        width[c] = {h: round(2 * half[k - 1], 4) for h, k in steps.items()}
    return {"coverage": coverage, "width_deg": width}


def calibrate(val_forecast_deg: np.ndarray, val_future_deg: np.ndarray, test_forecast_deg: np.ndarray,
              test_future_deg: np.ndarray, steps: dict[str, int], people: list[str] | None, split: str = "val") -> dict:
    """The manifest's `intervals`: half widths from the validation windows, scored on the test windows."""
    val_errors = np.abs(np.asarray(val_forecast_deg, np.float64) - val_future_deg)
    widths = half_widths(val_errors)
    return {"method": METHOD, "calibrated_on": {"split": split, "people": people, "windows": int(len(val_errors))},
            "half_width_deg": widths,
            "test": {"windows": int(len(test_forecast_deg)), **scores(np.abs(np.asarray(test_forecast_deg, np.float64) - test_future_deg), widths, steps)}}
