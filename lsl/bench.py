"""`kneecast lsl-bench`: the whole loop on loopback, and the issue's goals measured (docs/lsl.md "Goals").

    replay outlets -> bridge -> service (in this process, on 127.0.0.1) -> KneeForecast outlet -> an inlet here

Figures:
- bridge latency: LSL time of the newest sample when the window's last frame was sent -> forecast
  pushed on the outlet, less the service's own `latency_ms.total` (p50, p99);
- alignment: the frames the bridge sent against an offline interpolation (gait.alignment.align_offline)
  of every sample it pulled, with the same timestamps: the largest difference, per channel, in its units;
- accuracy: MAE per horizon of the forecasts read back from the outlet, against the offline evaluation
  of the same model on the recording as published (interpolated offline onto the same clock), at the
  same windows;
- drift: a simulated 10 minutes with one clock 100 ppm fast, through the aligner (events must be none).
"""

from __future__ import annotations

import asyncio
import secrets
import threading
from pathlib import Path

import numpy as np

from kneecast.gait.alignment import Aligner, AlignmentEvent, StreamSpec, align_offline, sample_and_hold

from .bridge import FORECAST_TYPE, Bridge, BridgeStats
from .replay import Publisher, Recording, load_published

REPO_MODELS = Path(__file__).resolve().parent.parent / "models"


def simulate_drift(minutes: float = 10.0, drift: float = 100e-6, update_s: float = 2.0, chunk_s: float = 0.02) -> dict:
    """EMG at 1 kHz on the local clock and an IMU at 200 Hz whose clock runs `drift` fast, its timestamps
    mapped back by an LSL-style time_correction re-measured every update_s (so they step back by
    drift x update_s at each update). Returns the aligner's events, frames, and on two sines the worst
    error against an ideal clock's sample-and-hold and the share of frames that picked another sample."""
    rate, imu_rate = 1000.0, 200.0
    signal = lambda t: np.stack([np.sin(2 * np.pi * 1.1 * t), np.cos(2 * np.pi * 0.7 * t)], axis=1)  # noqa: E731
    emg_true = np.arange(0.0, minutes * 60, 1 / rate) + 0.5
    imu_true = np.arange(0.0, minutes * 60, 1 / imu_rate) + 0.502
    imu_corrected = imu_true * (1 + drift) - drift * np.floor(imu_true / update_s) * update_s
    aligner = Aligner([StreamSpec("emg", rate, 2), StreamSpec("imu", imu_rate, 2)], rate)
    edges = np.arange(0.0, minutes * 60 + 1, chunk_s)
    emg_cut, imu_cut = np.searchsorted(emg_true, edges), np.searchsorted(imu_true, edges)
    emg_v, imu_v = signal(emg_true), signal(imu_true)
    events, frames, worst, moved, contiguous, expected = [], 0, 0.0, 0, True, None
    for k in range(len(edges) - 1):
        events += aligner.push(0, emg_true[emg_cut[k] : emg_cut[k + 1]], emg_v[emg_cut[k] : emg_cut[k + 1]])
        events += aligner.push(1, imu_corrected[imu_cut[k] : imu_cut[k + 1]], imu_v[imu_cut[k] : imu_cut[k + 1]])
        out = aligner.advance()
        events += out.events
        if out.first_seq is None:
            continue
        contiguous &= expected is None or out.first_seq == expected
        expected = out.first_seq + len(out.frames)
        ticks = (out.first_seq + np.arange(len(out.frames))) / rate
        ideal = sample_and_hold(ticks, imu_true, imu_v).astype(np.float32)
        error = np.abs(out.frames[:, 2:] - ideal).max(axis=1)
        worst, moved = max(worst, float(error.max())), moved + int((error > 0).sum())
        frames += len(out.frames)
    return {"minutes": minutes, "drift_ppm": drift * 1e6, "apart_ms": float((imu_true[-1] * drift) * 1e3),
            "events": events, "frames": frames, "expected_frames": int(minutes * 60 * rate), "contiguous": bool(contiguous),
            "worst_error": worst, "frames_on_another_sample": moved}  # fmt: skip


def drift_figures(minutes: float) -> dict:
    figures = simulate_drift(minutes)
    return {**figures, "events": len(figures["events"])}


class ForecastReader:
    """An inlet on the bridge's KneeForecast outlet, read in a thread: [(LSL timestamp, values)]."""

    def __init__(self, name: str, timeout_s: float = 10.0):
        import pylsl

        found = pylsl.resolve_bypred(f"name='{name}' and type='{FORECAST_TYPE}'", 1, timeout_s)
        if not found:
            raise RuntimeError(f"no {FORECAST_TYPE} outlet named {name!r} within {timeout_s:g} s")
        self.info = found[0]
        self.inlet = pylsl.StreamInlet(self.info, max_buflen=60)
        self.inlet.open_stream(timeout_s)
        self.samples: list[tuple[float, list[float]]] = []
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._run, name="kneecast-forecast-reader", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stopping.is_set():
            values, stamps = self.inlet.pull_chunk(timeout=0.1)
            self.samples += list(zip(stamps, values))

    def stop(self) -> list[tuple[float, list[float]]]:
        self.stopping.set()
        self.thread.join(5.0)
        return self.samples


def received(stats: BridgeStats) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every sample the bridge pulled, per stream: (LSL times after time_correction, mapped values)."""
    return [(np.concatenate([t for t, _ in chunks]), np.concatenate([v for _, v in chunks])) for chunks in stats.pulled]


def alignment_error(stats: BridgeStats) -> dict:
    """The sent frames against the offline interpolation of every pulled sample (same timestamps): over
    all frames, and over those outside hold runs (a stream that came later than the lookahead is held,
    and its late sample dropped, so the next slowest period after a run differs as well)."""
    first, frames = stats.sent[0][0], np.concatenate([f for _, f in stats.sent])
    seqs = np.concatenate([np.arange(s, s + len(f)) for s, f in stats.sent])
    pulled = received(stats)
    offline = align_offline(pulled, stats.specs, stats.sample_rate_hz, first, int(seqs[-1] - first) + 1)[seqs - first]
    error = np.abs(frames - offline)
    clean = np.ones(len(seqs), bool)
    for first, stop in hold_spans(stats):
        clean &= (seqs < first) | (seqs >= stop)
    holds = [e for e in stats.events if isinstance(e, AlignmentEvent) and e.action == "held"]
    per_channel = error.max(axis=0)
    worst = int(np.argmax(per_channel))
    return {"max_abs": float(per_channel[worst]), "worst_channel": stats.channels[worst], "frames": int(len(frames)),
            "held_frames": sum(e.frames for e in holds), "hold_runs": len(holds),
            "max_abs_outside_holds": float(error[clean].max()) if clean.any() else float("nan"),
            "contiguous": bool(np.all(np.diff(seqs) == 1))}  # fmt: skip


def hold_spans(stats: BridgeStats) -> list[tuple[int, int]]:
    """[first, stop) ticks of each hold run, widened by the slowest period after it (the late sample was
    dropped, so interpolation up to the next sample differs from offline as well)."""
    after = int(np.ceil(max(s.period_s for s in stats.specs) * stats.sample_rate_hz))
    return [(e.seq, e.seq + e.frames + after) for e in stats.events if isinstance(e, AlignmentEvent) and e.action == "held"]


def clean_forecasts(stats: BridgeStats, seqs: np.ndarray) -> np.ndarray:
    """Forecasts whose window and horizons touch no hold run."""
    horizon = int(round(max(stats.horizons_ms) * stats.sample_rate_hz / 1000))
    clean = np.ones(len(seqs), bool)
    for first, stop in hold_spans(stats):
        clean &= (seqs + horizon < first) | (seqs - stats.seq_len + 1 >= stop)
    return clean


def offline_evaluation(streams: list[tuple[np.ndarray, np.ndarray]], target: str, stats: BridgeStats, seqs: np.ndarray,
                       model_repository: Path) -> tuple[np.ndarray, np.ndarray]:
    """The model run directly (onnxruntime) on `streams` interpolated offline onto the bridge's clock, its
    preprocessing started at the bridge's first frame as the session's was; (forecasts, knee truth)."""
    from kneecast.gait.transforms import build_stream_transform
    from kneecast.service.repository import ModelRepository

    model = ModelRepository(model_repository).load(stats.model)
    first, last = stats.sent[0][0], int(seqs.max()) + int(round(max(stats.horizons_ms) * stats.sample_rate_hz / 1000))
    frames = align_offline(streams, stats.specs, stats.sample_rate_hz, first, last - first + 1)
    inputs = frames[:, [stats.channels.index(name) for name in model.channel_names]]
    if model.manifest.preprocessing:
        inputs = build_stream_transform(model.manifest.preprocessing, model.channel_names).apply(inputs)
    ends = seqs - first
    windows = np.stack([inputs[e - model.seq_len + 1 : e + 1] for e in ends]).astype(np.float32)
    knee = frames[:, stats.channels.index(target)]
    truth = np.stack([knee[ends + int(round(h * stats.sample_rate_hz / 1000))] for h in stats.horizons_ms], axis=1)
    return model.run(windows)[:, [model.horizons_ms.index(h) for h in stats.horizons_ms]], truth


async def loop(recording: Recording, url: str, prefix: str, stride: int, model: str | None,
               max_wait_ms: float | None) -> tuple[BridgeStats, tuple[list, object], float]:
    """Bridge, forecast reader, then the replay: (stats, (forecasts read, the outlet info), the replay t0)."""
    publisher = Publisher(recording)
    bridge = Bridge(recording.mapping(model), url, where="replay mapping", stride=stride, outlet_name=f"{prefix}-forecast",
                    max_wait_ms=max_wait_ms, record=True)  # fmt: skip
    started = asyncio.Event()
    task = asyncio.create_task(bridge.run(idle_stop_s=1.0, started=started))
    await asyncio.wait([task, asyncio.create_task(started.wait())], return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        task.result()  # raises what stopped the bridge
    reader = await asyncio.get_running_loop().run_in_executor(None, ForecastReader, f"{prefix}-forecast")
    t0 = publisher.start()
    try:
        stats = await task
    finally:
        publisher.stop()
    return stats, (reader.stop(), reader.inlet.info()), t0


def outlet_description(info) -> dict:
    """What a consumer of the KneeForecast outlet reads from its metadata."""
    desc, labels = info.desc(), []
    channel = desc.child("channels").child("channel")
    while not channel.empty():
        labels.append(channel.child_value("label"))
        channel = channel.next_sibling()
    return {"type": info.type(), "channels": labels, "nominal_srate": info.nominal_srate(),
            "timestamp": desc.child_value("timestamp"), "predicted_time": desc.child_value("predicted_time")}


def bench(recording: str = "synthetic", seconds: float = 20.0, model: str | None = None, stride: int = 10,
          model_repository: Path = REPO_MODELS, seed: int = 0, drift_minutes: float = 10.0,
          max_wait_ms: float | None = None, fmt: str | None = None) -> dict:
    """Run the loop once and measure every goal; returns the figures (docs/lsl.md). The server runs in
    its own process (`kneecast serve`), as a lab would run it, so the bridge does not share its GIL."""
    from kneecast.loadtest.server_process import ServerProcess

    prefix = f"kneecast-bench-{secrets.token_hex(3)}"
    published = load_published(recording, prefix=prefix, seconds=seconds, seed=seed, fmt=fmt)
    if not any(published.target and published.target in s.channels for s in published.streams):
        raise ValueError(f"{recording}: no stream carries the knee angle the forecasts are scored against")
    serve_args = ["--model-repository", str(model_repository), *(["--model", model] if model else [])]
    with ServerProcess(serve_args) as server:
        stats, (samples, reader_info), t0 = asyncio.run(loop(published, server.ws_url, prefix, stride, model, max_wait_ms))
    if not stats.sent or not samples:
        raise RuntimeError(f"the loop produced no forecast (frames sent {stats.frames_sent}, errors {stats.errors})")
    rate = stats.sample_rate_hz
    seqs = np.array([int(round(ts * rate)) for ts, _ in samples])
    through = np.array([values for _, values in samples], dtype=np.float64)
    logged = dict(stats.forecasts_log)
    stamps_match = all(seq in logged and np.allclose(logged[seq], v, atol=1e-4) for seq, v in zip(seqs, through))
    offline, truth = offline_evaluation(received(stats), published.target, stats, seqs, model_repository)
    own_clock = [(t0 + s.times, s.values) for s in published.streams]  # the replay's timestamps, no time_correction
    offline_own, truth_own = offline_evaluation(own_clock, published.target, stats, seqs, model_repository)
    clean = clean_forecasts(stats, seqs)
    mae_bridge = np.abs(through - truth).mean(axis=0)
    mae_offline = np.abs(offline - truth).mean(axis=0)
    latency = np.asarray(stats.bridge_latency_ms)
    return {
        "recording": recording, "trial": published.name, "max_wait_ms": max(s.period_s for s in stats.specs) * 1e3
        if max_wait_ms is None else max_wait_ms, "model": stats.model, "seconds": published.duration_s,
        "streams": {s.name: s.rate_hz for s in published.streams},
        "frames_sent": stats.frames_sent, "forecasts_read": len(samples),
        "forecast_timestamps_are_frame_times": stamps_match,
        "events": [e if isinstance(e, dict) else e.__dict__ for e in stats.events], "errors": stats.errors,
        "bridge_latency_ms": {"p50": float(np.percentile(latency, 50)), "p99": float(np.percentile(latency, 99))},
        "service_total_ms": {"p50": float(np.percentile(stats.service_total_ms, 50)),
                             "p99": float(np.percentile(stats.service_total_ms, 99))},
        "alignment": alignment_error(stats),
        "accuracy": {"horizons_ms": stats.horizons_ms, "mae_bridge_deg": mae_bridge.tolist(),
                     "mae_offline_deg": mae_offline.tolist(),
                     "mae_offline_own_clock_deg": np.abs(offline_own - truth_own).mean(axis=0).tolist(),
                     "max_mae_difference_deg": float(np.abs(mae_bridge - mae_offline).max()),
                     "max_forecast_difference_deg": float(np.abs(through - offline).max()),
                     "clean_forecasts": int(clean.sum()),
                     "max_forecast_difference_clean_deg": float(np.abs(through - offline)[clean].max()) if clean.any() else None},
        "outlet": outlet_description(reader_info),
        "drift": drift_figures(drift_minutes),
    }  # fmt: skip
