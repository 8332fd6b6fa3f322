"""service/degradation.py: a channel that repeats one value for the stated number of frames is flagged
once, recovers once when it varies, and the held 100 Hz knee never trips it."""

from __future__ import annotations

import numpy as np

from kneecast.service.degradation import FlatChannels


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
