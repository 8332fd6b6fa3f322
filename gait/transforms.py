"""EMG preprocessing as a streaming transform: identical on a whole recording and block by block.

Raw surface EMG is a zero-mean carrier whose AMPLITUDE follows muscle activation; the classic
envelope (band-pass, full-wave rectification, low-pass) turns it into a slow signal a forecaster can
read. The service must apply exactly what training applied, to frames that arrive in small blocks, so
every stage is causal and keeps its own state:

- `bandpass` / `lowpass`: linear-phase FIR filters (Hamming-windowed sinc), applied by convolution
  over [history, block]; the history is the stage's last taps-1 inputs. Causal, so a FIR of N taps
  delays its output by (N-1)/2 samples: the default envelope (41 + 61 taps) lags the EMG by 50 ms.
  After `reset()` the history is the first frame repeated, so a recording's start has no step.
- `rectify`: |x|, stateless.

A transform is built from JSON-ready specs (they go into a model manifest's `preprocessing` field),
each naming the stage and the channels it acts on; other channels pass through unchanged:

    [{"op": "bandpass", "channels": [...], "low_hz": 20, "high_hz": 450, "taps": 41, "rate_hz": 1000},
     {"op": "rectify", "channels": [...]},
     {"op": "lowpass", "channels": [...], "cutoff_hz": 8, "taps": 61, "rate_hz": 1000}]

numpy only, float64 inside, float32 out: offline and any block split agree to ~1e-7.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

OPS = ("bandpass", "lowpass", "rectify")


def emg_envelope(channels: list[str], rate_hz: float = 1000.0) -> list[dict]:
    """The default envelope specs for `channels`: band-pass 20-450 Hz, rectify, low-pass 8 Hz."""
    return [
        {"op": "bandpass", "channels": list(channels), "low_hz": 20.0, "high_hz": min(450.0, 0.45 * rate_hz),
         "taps": 41, "rate_hz": rate_hz},
        {"op": "rectify", "channels": list(channels)},
        {"op": "lowpass", "channels": list(channels), "cutoff_hz": 8.0, "taps": 61, "rate_hz": rate_hz},
    ]


def _sinc_lowpass(cutoff_hz: float, taps: int, rate_hz: float) -> np.ndarray:
    n = np.arange(taps) - (taps - 1) / 2
    h = 2 * cutoff_hz / rate_hz * np.sinc(2 * cutoff_hz / rate_hz * n) * np.hamming(taps)
    return h / h.sum()  # unit gain at DC


def fir_taps(spec: dict) -> np.ndarray:
    """The FIR coefficients of a `bandpass` or `lowpass` spec (odd `taps`, cutoffs below Nyquist)."""
    taps, rate = int(spec["taps"]), float(spec["rate_hz"])
    if taps < 3 or taps % 2 == 0:
        raise ValueError(f"{spec['op']}: taps must be odd and >= 3, got {taps}")
    edges = [spec["low_hz"], spec["high_hz"]] if spec["op"] == "bandpass" else [spec["cutoff_hz"]]
    if not all(0 < f < rate / 2 for f in edges) or sorted(edges) != edges:
        raise ValueError(f"{spec['op']}: cutoffs {edges} Hz must rise and lie in (0, {rate / 2}) Hz (rate {rate} Hz)")
    if spec["op"] == "lowpass":
        return _sinc_lowpass(spec["cutoff_hz"], taps, rate)
    band = _sinc_lowpass(spec["high_hz"], taps, rate) - _sinc_lowpass(spec["low_hz"], taps, rate)  # zero DC gain
    return band


class _Stage:
    def __init__(self, spec: dict, columns: list[int]):
        self.spec, self.columns = spec, columns
        self.taps = fir_taps(spec)[::-1].copy() if spec["op"] != "rectify" else None  # reversed: a dot product
        self.history: np.ndarray | None = None  # [taps-1, len(columns)] float64

    def reset(self) -> None:
        self.history = None

    def apply(self, x: np.ndarray) -> np.ndarray:  # [n, len(columns)] float64 -> same
        if self.taps is None:
            return np.abs(x)
        if self.history is None:
            self.history = np.repeat(x[:1], len(self.taps) - 1, axis=0)
        padded = np.concatenate([self.history, x])  # [taps-1+n, k]
        self.history = padded[len(padded) - (len(self.taps) - 1) :]
        windows = np.lib.stride_tricks.sliding_window_view(padded, len(self.taps), axis=0)  # [n, k, taps]
        return windows @ self.taps


class StreamTransform:
    """Stages over named channels; `apply` takes consecutive blocks of one stream, `reset` starts a new one."""

    def __init__(self, specs: list[dict], channel_names: list[str]):
        self.specs, self.channel_names = specs, list(channel_names)
        self.stages = [_Stage(spec, self._columns(spec)) for spec in specs]

    def _columns(self, spec: dict) -> list[int]:
        if spec.get("op") not in OPS:
            raise ValueError(f"preprocessing op {spec.get('op')!r} unknown; known: {', '.join(OPS)}")
        missing = [c for c in spec.get("channels", []) if c not in self.channel_names]
        if missing or not spec.get("channels"):
            raise ValueError(f"preprocessing {spec['op']!r}: channel(s) {missing or '(none given)'} not among "
                             f"{self.channel_names}")
        return [self.channel_names.index(c) for c in spec["channels"]]

    def reset(self) -> None:
        for stage in self.stages:
            stage.reset()

    def apply(self, frames: np.ndarray) -> np.ndarray:  # [n, C] -> [n, C] float32
        frames = np.asarray(frames)
        if frames.ndim != 2 or frames.shape[1] != len(self.channel_names):
            raise ValueError(f"frames of shape {frames.shape}, expected [n, {len(self.channel_names)}] "
                             f"({', '.join(self.channel_names)})")
        out = frames.astype(np.float64)
        if len(out) == 0:
            return out.astype(np.float32)
        for stage in self.stages:
            out[:, stage.columns] = stage.apply(out[:, stage.columns])
        return out.astype(np.float32)


def build_stream_transform(specs: list[dict], channel_names: list[str]) -> StreamTransform:
    """A stateful transform of frames [n, C] in `channel_names` order, from JSON-ready `specs`."""
    return StreamTransform(specs, channel_names)


def transform_trial(trial, specs: list[dict]):
    """A copy of a gait.recording.Trial with `specs` applied to the whole recording (the offline path)."""
    transform = build_stream_transform(specs, trial.schema.names)
    return replace(trial, data=transform.apply(trial.data), notes={**trial.notes, "preprocessing": specs})
