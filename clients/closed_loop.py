"""`kneecast closed-loop`: what a forecast is worth to a lagging actuator.

An actuator tracks the wearer's knee through a pure transport delay (`--lag-ms`) and a second-order
position loop (`--bandwidth-hz`, `--damping`): x'' = wn^2 (u - x) - 2 zeta wn x', the joint at t
being x(t - lag). Three commands u drive it side by side, each causal:

- `hold`: the last measured knee angle (no feedforward);
- `constant_velocity`: that angle plus its velocity over the last 10 ms times the horizon;
- `kneecast`: the newest forecast that had *arrived* by then (its window's last frame plus the
  service's measured latency), read from its trajectory at the horizon that covers the lag (its last
  step when the horizon is beyond the model's reach, `model_reach_ms`).

The horizon is the transport delay plus the loop's low-frequency group delay (2 zeta / wn) plus,
through a server (`--url`), the forecasts' measured median latency from the frame's send to the
forecast's arrival; offline (no `--url`) the model runs here on onnxruntime, with the manifest's
preprocessing, and no service latency is counted. The report: RMS and peak tracking error of the
joint against the true knee, and the delay that remains (the cross-correlation peak), per command.

The actuator's parameters are stated, not measured: an 8 Hz, 0.7-damped position loop is an
assumption to replace with your actuator's; the delay is the --lag-ms given.
"""

from __future__ import annotations

import asyncio
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kneecast.gait.recording import Trial

SETTLE_S = 0.3  # the first stretch after the first forecast is left out: the actuator starts at rest
VELOCITY_FRAMES = 10  # constant velocity over the last 10 ms (one 100 Hz motion-capture period)
MAX_LAG_MS = 200  # the residual-lag search range


@dataclass(frozen=True)
class Actuator:
    lag_ms: float
    bandwidth_hz: float = 8.0
    damping: float = 0.7

    @property
    def group_delay_ms(self) -> float:
        """The position loop's delay at low frequency, 2 zeta / wn."""
        return 1e3 * 2 * self.damping / (2 * math.pi * self.bandwidth_hz)

    def track(self, command: np.ndarray, rate_hz: float) -> np.ndarray:
        """The joint angle over time for a command [T] (deg), starting at rest on the first command."""
        wn, dt = 2 * math.pi * self.bandwidth_hz, 1.0 / rate_hz
        x, v, out = float(command[0]), 0.0, np.empty(len(command))
        for t, u in enumerate(command):
            v += dt * (wn * wn * (u - x) - 2 * self.damping * wn * v)
            x += dt * v
            out[t] = x
        delay = int(round(self.lag_ms * rate_hz / 1e3))
        return np.concatenate([np.full(delay, out[0]), out[: len(out) - delay]])


@dataclass
class Forecasts:
    """Every forecast of one recording: the frame its window ended on, the frame by which it had
    arrived, and its trajectory [n, pred_len] (step k at k frames ahead)."""

    seq: np.ndarray
    arrived: np.ndarray
    trajectory: np.ndarray
    latency_ms: np.ndarray  # per forecast, 0 offline


def offline_forecaster(model_dir: Path, stride: int):
    """trial -> its Forecasts, the model run here (onnxruntime, the manifest's preprocessing as a fresh
    stream per trial) on every stride-th window; the manifest and session are opened once."""
    import onnxruntime as ort

    from kneecast.gait.transforms import build_stream_transform
    from kneecast.manifest import load_manifest

    manifest = load_manifest(model_dir / "manifest.json")
    session = ort.InferenceSession(str(model_dir / manifest.files["fp32"].path), providers=["CPUExecutionProvider"])
    name, seq_len = session.get_inputs()[0].name, manifest.seq_len

    def forecasts_of(trial: Trial) -> Forecasts:
        frames = model_frames(trial, manifest.channel_names)
        if manifest.preprocessing:
            frames = build_stream_transform(manifest.preprocessing, manifest.channel_names).apply(frames)
        ends = np.arange(seq_len - 1, len(frames), stride)
        windows = np.lib.stride_tricks.sliding_window_view(frames, seq_len, axis=0)[ends - seq_len + 1].transpose(0, 2, 1)
        out = np.concatenate([session.run(None, {name: np.ascontiguousarray(windows[i : i + 256])})[0] for i in range(0, len(windows), 256)])
        return Forecasts(ends, ends, out, np.zeros(len(ends)))

    return forecasts_of


def served_forecasts(url: str, trial: Trial, model_channels: list[str], stride: int, model: str | None, token: str | None) -> Forecasts:
    """The recording streamed to a server at its real rate; each forecast's arrival from its measured latency."""
    from kneecast.clients.replay import stream

    frames = model_frames(trial, model_channels)
    log, _ = asyncio.run(stream(url, frames, realtime=True, chunk=stride, stride=stride, horizons_ms=None, encoding="binary",
                                token=token, trajectory=True, model=model, quiet=True))  # fmt: skip
    if not log.predictions:
        raise RuntimeError(f"no forecast came back from {url} (errors: {log.errors or 'none'})")
    seq = np.array([p.seq for p in log.predictions])
    latency = np.array(log.latencies_ms)
    arrived = seq + np.ceil(latency * trial.sample_rate_hz / 1e3).astype(int)
    return Forecasts(seq, arrived, np.array([p.trajectory for p in log.predictions]), latency)


def model_frames(trial: Trial, model_channels: list[str]) -> np.ndarray:
    missing = [c for c in model_channels if c not in trial.schema.names]
    if missing:
        raise ValueError(f"recording {trial.name!r} lacks the model's channels {', '.join(missing)}")
    return np.ascontiguousarray(trial.data[:, [trial.schema.names.index(c) for c in model_channels]], dtype=np.float32)


def commands(knee: np.ndarray, forecasts: Forecasts, horizon: int) -> dict[str, np.ndarray]:
    """The three commands per frame (deg); before the first forecast arrives, kneecast's is the hold."""
    shifted = np.concatenate([np.full(VELOCITY_FRAMES, knee[0]), knee[:-VELOCITY_FRAMES]])
    velocity = (knee - shifted) / VELOCITY_FRAMES
    forecast = knee.astype(np.float64).copy()
    order = np.argsort(forecasts.arrived, kind="stable")
    pred_len = forecasts.trajectory.shape[1]
    for n, i in enumerate(order):
        start = forecasts.arrived[i]
        end = min(forecasts.arrived[order[n + 1]] if n + 1 < len(order) else len(knee), len(knee))
        if start >= len(knee) or end <= start:
            continue
        steps = np.minimum(np.arange(start, end) - forecasts.seq[i] + horizon, pred_len) - 1  # step k is index k - 1
        forecast[start:end] = forecasts.trajectory[i][steps]
    return {"hold": knee.astype(np.float64), "constant_velocity": knee + velocity * horizon, "kneecast": forecast}


def residual_lag_ms(joint: np.ndarray, knee: np.ndarray, rate_hz: float) -> float:
    """How far the joint still trails the knee: the lag of the cross-correlation peak (ms, + = behind)."""
    a, b = joint - joint.mean(), knee - knee.mean()
    span = int(MAX_LAG_MS * rate_hz / 1e3)
    scores = [float(np.dot(a[lag:], b[: len(b) - lag])) if lag >= 0 else float(np.dot(a[:lag], b[-lag:])) for lag in range(-span, span + 1)]
    return (int(np.argmax(scores)) - span) * 1e3 / rate_hz


def closed_loop(trials: list[Trial], actuator: Actuator, forecasts_of, stride: int = 10) -> dict:
    """Track every trial with each command; `forecasts_of(trial)` gives its Forecasts."""
    errors: dict[str, list[np.ndarray]] = {"hold": [], "constant_velocity": [], "kneecast": []}
    lags: dict[str, list[float]] = {name: [] for name in errors}
    latencies, horizon, traces, pred_len = [], None, [], None
    for trial in trials:
        rate, knee = trial.sample_rate_hz, trial.target.astype(np.float64)
        forecasts = forecasts_of(trial)
        pred_len = int(round(forecasts.trajectory.shape[1] * 1e3 / rate))
        latencies += forecasts.latency_ms.tolist()
        latency = float(np.median(forecasts.latency_ms))
        horizon = int(round((actuator.lag_ms + actuator.group_delay_ms + latency) * rate / 1e3))
        start = int(forecasts.arrived.min() + SETTLE_S * rate)
        if start >= len(knee) - int(0.5 * rate):
            continue  # shorter than a window, the settling and half a second to score
        joints = {}
        for name, command in commands(knee, forecasts, horizon).items():
            joints[name] = actuator.track(command, rate)
            errors[name].append(joints[name][start:] - knee[start:])
            lags[name].append(residual_lag_ms(joints[name][start:], knee[start:], rate))
        traces.append((trial, knee, joints, start))
    if not errors["hold"]:
        raise ValueError("no recording is long enough to score (a window, 0.3 s of settling and 0.5 s)")
    result = {name: {"rms_deg": round(float(np.sqrt(np.mean(np.concatenate(e) ** 2))), 3),
                     "peak_deg": round(float(np.max(np.abs(np.concatenate(e)))), 3),
                     "residual_lag_ms": round(float(np.median(lags[name])), 1)} for name, e in errors.items()}  # fmt: skip
    return {"lag_ms": actuator.lag_ms, "actuator": {"bandwidth_hz": actuator.bandwidth_hz, "damping": actuator.damping,
                                                    "group_delay_ms": round(actuator.group_delay_ms, 1)},
            "horizon_ms": horizon, "model_reach_ms": pred_len, "forecast_latency_ms": {"p50": round(float(np.median(latencies)), 2), "p99": round(float(np.percentile(latencies, 99)), 2)},
            "recordings": [t.name for t, *_ in traces], "scored_s": round(sum(len(e) for e in errors["hold"]) / trials[0].sample_rate_hz, 1),
            "commands": result,
            "rms_reduction_vs_hold": round(1.0 - result["kneecast"]["rms_deg"] / result["hold"]["rms_deg"], 3),
            "_traces": traces}  # fmt: skip


def plot(path: Path, report: dict, span_s: float = 3.0) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trial, knee, joints, start = report["_traces"][0]
    rate = trial.sample_rate_hz
    stop = min(len(knee), start + int(span_s * rate))
    t = np.arange(start, stop) / rate
    fig, axis = plt.subplots(figsize=(11, 4.5))
    axis.plot(t, knee[start:stop], color="black", linewidth=2, label="wearer's knee")
    for name, joint in joints.items():
        r = report["commands"][name]
        axis.plot(t, joint[start:stop], linewidth=1.2, label=f"joint fed {name} (RMS {r['rms_deg']:.2f} deg, lag {r['residual_lag_ms']:+.0f} ms)")
    axis.set_xlabel("time in recording, s")
    axis.set_ylabel("knee flexion, deg")
    axis.set_title(f"{trial.name}: actuator lag {report['lag_ms']:g} ms, horizon {report['horizon_ms']} ms", fontsize=10)
    axis.grid(True, alpha=0.3)
    axis.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_json(path: Path, report: dict) -> None:
    from kneecast import provenance

    document = {"provenance": provenance.provenance(), **{k: v for k, v in report.items() if not k.startswith("_")}}
    path.write_text(json.dumps(document, indent=1) + "\n")
