"""The forecast intervals export calibrates (export/intervals.py): the split-conformal quantile against
worked examples, and the scores it reports on test windows."""

from __future__ import annotations

import numpy as np
import pytest

from kneecast.export.intervals import calibrate, half_widths, scores


def test_the_half_width_is_the_finite_sample_conformal_quantile():
    # n = 9 errors 1..9 at one step: coverage c takes the ceil((n + 1) c)-th smallest
    errors = np.arange(1.0, 10.0)[:, None]
    assert half_widths(errors, (0.8, 0.5)) == {"0.8": [8.0], "0.5": [5.0]}
    with pytest.raises(ValueError, match="9 calibration windows cannot give 95% intervals: at least 19 are needed"):
        half_widths(errors, (0.95,))


def test_each_step_has_its_own_width_and_the_order_of_windows_does_not_matter():
    rng = np.random.default_rng(0)
    errors = np.abs(rng.normal(size=(99, 3))) * np.array([1.0, 2.0, 4.0])
    widths = half_widths(errors, (0.9,))["0.9"]
    assert widths == half_widths(errors[::-1], (0.9,))["0.9"]
    assert widths == [float(np.sort(errors[:, k])[89].round(6)) for k in range(3)]  # ceil(100 * 0.9) = 90th
    assert widths[0] < widths[1] < widths[2]


def test_scores_count_the_windows_inside_and_the_width_is_twice_the_half_width():
    errors = np.array([[0.5, 1.0], [1.5, 3.0], [2.5, 0.0], [0.0, 5.0]])
    got = scores(errors, {"0.9": [1.5, 3.0]}, {"1": 1, "2": 2})
    assert got == {"coverage": {"0.9": {"1": 0.75, "2": 0.75}}, "width_deg": {"0.9": {"1": 3.0, "2": 6.0}}}


def test_calibrate_uses_the_validation_windows_and_scores_the_test_windows():
    rng = np.random.default_rng(1)
    truth_val, truth_test = rng.normal(size=(5000, 4)), rng.normal(size=(4000, 4))
    forecast_val = truth_val + rng.normal(scale=0.5, size=truth_val.shape)
    forecast_test = truth_test + rng.normal(scale=0.5, size=truth_test.shape)  # the same error law
    intervals = calibrate(forecast_val, truth_val, forecast_test, truth_test, {"1": 1, "4": 4}, ["P1", "P2"])
    assert intervals["calibrated_on"] == {"split": "val", "people": ["P1", "P2"], "windows": 5000}
    assert len(intervals["half_width_deg"]["0.9"]) == 4 and intervals["test"]["windows"] == 4000
    for c in ("0.8", "0.9", "0.95"):
        for h in ("1", "4"):
            assert abs(intervals["test"]["coverage"][c][h] - float(c)) < 0.02  # exchangeable: covers as stated
