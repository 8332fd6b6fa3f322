"""service/degradation.py: a channel that repeats one value for the stated number of frames is flagged
once, recovers once when it varies, and the held 100 Hz knee never trips it; a session's running error
is flagged once above twice the validation 90 % error, and recovers once below it."""

from __future__ import annotations

import numpy as np

from kneecast.service.degradation import ERROR_RATIO, RECOVER_RATIO, FlatChannels, RunningError


def feed(detector: FlatChannels, data: np.ndarray, chunk: int = 10) -> list[tuple[int, str, int]]:
    events = []
    for start in range(0, len(data), chunk):
        flat, recovered = detector.frames(data[start : start + chunk])
        events += [(start + chunk - 1, "flat", c) for c in flat] + [(start + chunk - 1, "recovered", c) for c in recovered]
    return events


def test_a_channel_flat_for_the_stated_frames_is_flagged_once_and_recovers_once():
    rng = np.random.default_rng(0)
    data = rng.normal(size=(3000, 3))
    data[1000:2000, 1] = 0.25  # channel 1 disconnected for 1 s at 1 kHz
    events = feed(FlatChannels(3, flat_frames=500), data)
    assert events == [(1499, "flat", 1), (2009, "recovered", 1)]  # 500 frames in; the first message that varies


def test_a_flat_run_across_messages_of_any_size_counts_whole():
    data = np.zeros((600, 1))
    data[:50, 0] = np.arange(50)
    assert feed(FlatChannels(1, flat_frames=500), data, chunk=7)[0][1:] == ("flat", 0)
    assert feed(FlatChannels(1, flat_frames=500), data[:548], chunk=1) == []  # 498 equal frames: not yet


def test_the_knee_held_at_100_hz_on_a_1_khz_clock_is_not_flat():
    knee = np.repeat(np.sin(np.arange(300) / 10.0), 10)[:, None]  # each value held for 10 frames
    assert feed(FlatChannels(1, flat_frames=500), knee) == []


def test_the_running_error_is_flagged_above_twice_the_validation_error_and_recovers_below_it():
    reference = np.array([1.0, 3.0])  # the 90 % half widths at two horizons: errors summing to 4 deg are a ratio of 1
    running = RunningError(reference, window=4)
    assert running.scored(np.full((3, 2), 20.0)) is None and running.ratio is None  # ratios 10, 10, 10: under a window
    assert running.scored(np.array([[0.0, 0.0]])) == "forecast_degraded"  # (10 + 10 + 10 + 0) / 4 = 7.5 > 2
    assert running.scored(np.array([[2.0, 2.0]] * 2)) is None  # (1 + 1 + 10 + 0) / 4 = 3: still flagged, told once
    assert running.scored(np.array([[1.0, 2.0]])) == "forecast_recovered"  # (1 + 1 + 0.75 + 0) / 4 = 0.6875 < 1
    assert running.scored(np.array([[4.0, 4.0]])) is None  # (1 + 1 + 0.75 + 2) / 4 = 1.19: between the two, no notice
    assert running.scored(np.array([[16.0, 16.0]])) == "forecast_degraded"  # (8 + 1 + 0.75 + 2) / 4 = 2.94: a new episode
    assert running.ratio == 2.9375 and (ERROR_RATIO, RECOVER_RATIO) == (2.0, 1.0)
