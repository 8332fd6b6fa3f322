"""service/live_accuracy.py against worked examples: each forecast scored once its last target frame
arrived, a gap's forecasts dropped, and the quantile-tracking update of the half widths."""

from __future__ import annotations

import numpy as np
import pytest

from kneecast.service.live_accuracy import STEP_SHARE, LiveAccuracy


def test_a_forecast_is_scored_when_its_last_target_frame_arrives():
    live = LiveAccuracy(steps=[1, 2], coverages=[0.5], half_widths=[[1.0, 1.0]], max_frames=4)
    live.forecast(0, np.array([10.0, 20.0]))  # the window ending at frame 0: frames 1 and 2 ahead
    assert live.frames(0, np.array([0.0])) is None and live.frames(1, np.array([10.5])) is None  # frame 2 not here yet
    scored = live.frames(2, np.array([22.0]))
    np.testing.assert_allclose(scored.abs_error_deg, [[0.5, 2.0]])
    assert scored.missed.tolist() == [[[False, True]]]
    # a hit lowers the half width by eta * (1 - c), a miss raises it by eta * c (eta = STEP_SHARE * 1.0)
    np.testing.assert_allclose(live.half, [[1.0 - STEP_SHARE * 0.5, 1.0 + STEP_SHARE * 0.5]])
    lower, upper = live.bounds(np.array([5.0, 6.0]))
    np.testing.assert_allclose(upper - lower, 2 * live.half)


def test_the_interval_a_forecast_was_sent_with_is_the_one_it_is_scored_against():
    live = LiveAccuracy(steps=[1], coverages=[0.9], half_widths=[[1.0]], max_frames=4)
    live.forecast(0, np.array([0.0]))
    live.forecast(1, np.array([0.0]))
    scored = live.frames(0, np.array([0.0, 3.0, 0.95]))  # both truths in one message
    assert scored.missed[:, 0, 0].tolist() == [True, False]  # 0.95 <= 1.0, the width sent, though it then grew
    assert scored.half_width_deg[:, 0, 0].tolist() == [1.0, 1.0]  # both sent before either was scored
    assert live.half[0, 0] == pytest.approx(1.0 + STEP_SHARE * (0.9 - 0.1))


def test_forecasts_whose_truth_a_gap_skipped_are_dropped_unscored():
    live = LiveAccuracy(steps=[1, 3], coverages=[], half_widths=np.zeros((0, 2)), max_frames=4)
    live.frames(0, np.zeros(5))
    live.forecast(4, np.array([1.0, 1.0]))  # needs frames 5 and 7
    live.forecast(9, np.array([2.0, 2.0]))  # needs frames 10 and 12
    scored = live.frames(6, np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))  # frames 6..12: frame 5 was skipped
    np.testing.assert_allclose(scored.abs_error_deg, [[2.0, 2.0]])  # only the second
    assert scored.seq == [9]
    assert not live.pending


def test_coverage_over_a_long_stretch_approaches_the_target_whatever_the_errors():
    rng = np.random.default_rng(0)
    live = LiveAccuracy(steps=[1], coverages=[0.9], half_widths=[[0.5]], max_frames=1)  # calibrated far too narrow
    misses = []
    for seq in range(20000):
        live.forecast(seq, np.array([0.0]))
        scored = live.frames(seq + 1, rng.normal(scale=3.0, size=1))  # errors 6x what calibration saw
        misses.append(bool(scored.missed[0, 0, 0]))
    assert abs(np.mean(misses[5000:]) - 0.1) < 0.01
    assert live.half[0, 0] == pytest.approx(3.0 * 1.645, rel=0.1)  # the 90 % half width of N(0, 3)


def test_horizons_in_any_order_wait_for_their_longest_and_seqs_near_2_64_work():
    live = LiveAccuracy(steps=[3, 1], coverages=[], half_widths=np.zeros((0, 2)), max_frames=2)
    base = 2**64 - 10  # the protocol's seqs go up to 2**64 - 1
    live.frames(base, np.array([0.0]))
    live.forecast(base, np.array([3.0, 1.0]))
    assert live.frames(base + 1, np.array([1.0])) is None  # step 3 not here yet
    assert live.frames(base + 2, np.array([2.0])) is None
    scored = live.frames(base + 3, np.array([3.5]))
    np.testing.assert_allclose(scored.abs_error_deg, [[0.5, 0.0]])
    assert scored.seq == [base]  # exact: beyond int64


def test_a_jump_of_any_size_in_seq_costs_one_history_at_most():
    live = LiveAccuracy(steps=[1], coverages=[], half_widths=np.zeros((0, 1)), max_frames=4)
    live.frames(0, np.zeros(4))
    live.forecast(3, np.array([0.0]))
    assert live.frames(2**63, np.zeros(4)) is None and not live.pending  # its truth was skipped
