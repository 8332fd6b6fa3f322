"""The EMG envelope transform: online (any block split) == offline, and it does what an envelope must."""

from __future__ import annotations

import json

import numpy as np
import pytest

from kneecast.gait.transforms import build_stream_transform, emg_envelope, fir_taps

NAMES = ["emg_a", "emg_b", "knee"]
RATE = 1000.0


def recording(n: int = 3000, seed: int = 0) -> np.ndarray:
    """Two raw-EMG-like channels (noise carrier x slow activation, plus a DC offset) and a knee angle."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    activation = 0.5 + 0.5 * np.sin(2 * np.pi * 1.0 * t)  # 1 Hz "strides"
    emg = rng.standard_normal((n, 2)) * activation[:, None] * [1.0, 3.0] + [0.2, -0.5]
    knee = 30 + 30 * np.sin(2 * np.pi * 1.0 * t)
    return np.column_stack([emg, knee]).astype(np.float32)


def specs() -> list[dict]:
    return json.loads(json.dumps(emg_envelope(["emg_a", "emg_b"], RATE)))  # specs survive JSON


@pytest.mark.parametrize("blocks", [[1] * 50 + [7, 13, 100], [16], [250, 3, 999]])
def test_online_equals_offline(blocks):
    x = recording()
    offline = build_stream_transform(specs(), NAMES).apply(x)
    online_t = build_stream_transform(specs(), NAMES)
    sizes, start, parts = iter(blocks * 1000), 0, []
    while start < len(x):
        n = next(sizes)
        parts.append(online_t.apply(x[start : start + n]))
        start += n
    online = np.concatenate(parts)
    assert online.dtype == np.float32 and online.shape == x.shape
    np.testing.assert_allclose(online, offline, atol=1e-6, rtol=0)
    online_t.reset()  # a new session starts from scratch, exactly like a fresh transform
    np.testing.assert_allclose(online_t.apply(x[:500]), offline[:500], atol=1e-6, rtol=0)


def test_envelope_tracks_activation_and_leaves_other_channels():
    x = recording()
    y = build_stream_transform(specs(), NAMES).apply(x)
    np.testing.assert_array_equal(y[:, 2], x[:, 2])  # the knee is not an EMG channel: untouched
    settled = y[200:]
    assert (settled[:, :2] > -0.05).all()  # an envelope of a rectified signal stays (about) non-negative
    t = np.arange(len(x))[200:] / RATE
    activation = 0.5 + 0.5 * np.sin(2 * np.pi * (t - 0.050))  # the envelope lags the EMG by 50 ms
    for col, gain in ((0, 1.0), (1, 3.0)):
        assert np.corrcoef(settled[:, col], activation)[0, 1] > 0.9
        assert abs(settled[:, col].mean() - gain * 0.5 * np.sqrt(2 / np.pi)) < 0.1 * gain  # E|N(0,s)|, DC removed


def test_filters_have_the_specified_gains():
    band, low = (fir_taps(s) for s in specs() if s["op"] != "rectify")
    gain = lambda h, f: abs(np.sum(h * np.exp(-2j * np.pi * f / RATE * np.arange(len(h)))))
    assert gain(band, 0.0) < 1e-9 and gain(band, 150.0) == pytest.approx(1.0, abs=0.02)
    assert gain(low, 0.0) == pytest.approx(1.0) and gain(low, 100.0) < 0.01


def test_bad_specs_and_frames_are_named():
    with pytest.raises(ValueError, match="op 'notch' unknown"):
        build_stream_transform([{"op": "notch", "channels": ["emg_a"]}], NAMES)
    with pytest.raises(ValueError, match=r"channel\(s\) \['emg_z'\] not among"):
        build_stream_transform([{"op": "rectify", "channels": ["emg_z"]}], NAMES)
    with pytest.raises(ValueError, match="taps must be odd"):
        build_stream_transform([{**specs()[2], "taps": 60}], NAMES)
    with pytest.raises(ValueError, match=r"expected \[n, 3\]"):
        build_stream_transform(specs(), NAMES).apply(np.zeros((4, 2), np.float32))
