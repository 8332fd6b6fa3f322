"""`kneecast replay`: stream a recording to a server and see how well the forecasts track the knee.

RECORDING is `synthetic` (a fresh synthetic walking trial), a Camargo-layout tree (ABxx/<date>/<mode>/
<sensor>/<trial>.csv|mat; `--trial` picks one), a C3D file with its `--format` (`--trial` picks a side's
trial), or a delimited-text file: the UCI lower-limb format is recognised by its header, anything else
needs `--format` (a bundled format name or a FORMAT.json).

Channels: the server wants every model channel in every frame (docs/PROTOCOL.md 1.1: `channels` must
name each model channel exactly once; there is no subset mode). A recording with fewer channels (the
UCI file has 5 of the bundled model's 40) is refused with the list of what is missing, unless
`--fill-missing zero` is given: then the missing channels are streamed as 0.0, the run says so on
every output, and the forecasts show what the model makes of a sensor set it was not trained on.
Recording channels the model does not read are dropped (and named).

Pacing: `--realtime` (default) sends `chunk` frames every chunk/rate seconds, as a device would.
`--fast` sends in lock-step instead: one message, then wait for the server's answer to it, so every
window is forecast (an unpaced burst would have most windows replaced as stale, by the protocol's
freshest-window-wins policy).

The plot needs matplotlib (the `tools` extra), which the serving install lacks: replay checks for it
before streaming, says so in one line, and writes the CSV alone.
"""

from __future__ import annotations

import asyncio
import csv
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kneecast.clients.stream import KneecastError, Notice, Prediction, StreamClient, read_messages
from kneecast.gait.recording import Trial

UCI_SIGNATURE = "Channel 1: 'RF'"


def load_recording(recording: str, *, fmt: str | None = None, trial: str | None = None,
                   seconds: float | None = None, seed: int = 0) -> Trial:
    """The Trial that `recording` names (see the module docstring), optionally cut to `seconds`."""
    if recording == "synthetic":
        from kneecast.gait.synth import generate_trials

        minutes = (seconds or 30.0) / 60.0
        loaded = generate_trials(subjects=1, minutes=minutes, seed=seed, modes=("levelground",))[0]
    else:
        path = Path(recording)
        if path.is_dir():
            from kneecast.gait.camargo import load_camargo

            trials = load_camargo(path)
            matches = [t for t in trials if trial is None or trial.lower() in t.name.lower()]
            if not matches:
                raise ValueError(f"{path}: no trial matching {trial!r} (has {[t.name for t in trials][:10]} ...)")
            loaded = matches[0]
        elif path.is_file() and path.suffix.lower() == ".c3d":
            from kneecast.gait.c3d import load_c3d

            if fmt is None:
                raise ValueError(f"{path}: a C3D recording needs --format (a C3D format file or a bundled name, e.g. biomechzoo)")
            trials = load_c3d([path], fmt)
            matches = [t for t in trials if trial is None or trial.lower() in t.name.lower()]
            if not matches:
                raise ValueError(f"{path}: no trial matching {trial!r} (has {[t.name for t in trials]})")
            loaded = matches[0]
        elif path.is_file():
            from kneecast.gait.generic import load_text, load_uci_lowerlimb

            if fmt:
                loaded = load_text(path, fmt)
            else:
                with open(path, encoding="utf-8", errors="replace") as f:
                    head = f.read(2000)
                if UCI_SIGNATURE not in head:
                    raise ValueError(f"{path}: not a recognised recording format; give --format "
                                     f"(a gait/formats config name or JSON path)")
                loaded = load_uci_lowerlimb(path)
        else:
            raise FileNotFoundError(f"{recording}: no such file or directory (or use 'synthetic')")
    if seconds is not None:
        loaded.data = loaded.data[: int(seconds * loaded.sample_rate_hz)]
    return loaded


def map_channels(trial: Trial, model_channels: list[str], fill_missing: str | None) -> tuple[np.ndarray, list[str], list[str]]:
    """Frames [T, N] in the model's channel order; (frames, filled channel names, dropped names)."""
    names = trial.schema.names
    missing = [c for c in model_channels if c not in names]
    dropped = [c for c in names if c not in model_channels]
    if missing and fill_missing != "zero":
        raise ValueError(
            f"recording {trial.name!r} has {len(names)} channels but the model reads {len(model_channels)}; "
            f"missing {len(missing)}: {', '.join(missing)}. The server needs every channel; pass "
            f"--fill-missing zero to stream the missing ones as 0.0 (forecasts will show it)")
    frames = np.zeros((len(trial.data), len(model_channels)), dtype=np.float32)
    for i, name in enumerate(model_channels):
        if name in names:
            frames[:, i] = trial.data[:, names.index(name)]
    return frames, missing, dropped


@dataclass
class ReplayLog:
    """What came back: one row per prediction, and client-side latencies."""

    send_times: np.ndarray  # perf_counter at which message k was sent (nan until then)
    chunk: int
    predictions: list[Prediction] = field(default_factory=list)
    latencies_ms: list[float] = field(default_factory=list)
    errors: dict = field(default_factory=dict)
    stale: int = 0
    frames_sent: int = 0

    def record(self, prediction: Prediction) -> None:
        sent = self.send_times[prediction.seq // self.chunk]
        self.predictions.append(prediction)
        self.latencies_ms.append((prediction.received_at - sent) * 1000.0)
        self.stale += prediction.stale_replaced

    def status_line(self, elapsed: float, total_frames: int) -> str:
        lat = np.asarray(self.latencies_ms)
        p50, p99 = (np.percentile(lat, [50, 99]) if len(lat) else (float("nan"), float("nan")))
        errors = sum(self.errors.values())
        return (f"[{elapsed:6.1f} s] frames sent {self.frames_sent}/{total_frames}  forecasts {len(self.predictions)}  "
                f"latency p50 {p50:.2f} ms p99 {p99:.2f} ms  stale {self.stale}  errors {errors}")


async def stream(url: str, frames: np.ndarray, *, realtime: bool, chunk: int, stride: int,
                 horizons_ms: list[float] | None, encoding: str, token: str | None = None,
                 intervals: list[float] | None = None, trajectory: bool = False, model: str | None = None,
                 status_every_s: float = 1.0, quiet: bool = False) -> tuple[ReplayLog, dict]:
    """Send `frames` [T, N] (model channel order), collect predictions; returns (log, the ready message)."""
    n_messages = len(frames) // chunk
    log = ReplayLog(send_times=np.full(n_messages, np.nan), chunk=chunk)
    async with StreamClient(url, token=token) as client:
        ready = await client.start(stride=stride, horizons_ms=horizons_ms, encoding=encoding, intervals=intervals,
                                   trajectory=trajectory, model=model)
        if ready.sample_rate_hz <= 0:
            raise KneecastError("bad_server_message", f"ready reports sample_rate_hz {ready.sample_rate_hz}")
        answered = asyncio.Event()
        last_seq = n_messages * chunk - 1

        def on_error(error: KneecastError) -> None:
            log.errors[error.code] = log.errors.get(error.code, 0) + 1
            if not quiet:
                print(f"server error: {error}", flush=True)
            answered.set()

        def on_message(message) -> bool:
            if isinstance(message, Prediction) or (isinstance(message, Notice) and message.type == "warming"):
                answered.set()
            if isinstance(message, Prediction):
                log.record(message)
                return message.seq + stride > last_seq
            return False

        receive_task = asyncio.create_task(read_messages(client, on_message, on_error))
        t0 = time.perf_counter()
        next_status = t0 + status_every_s
        period = chunk / ready.sample_rate_hz
        for k in range(n_messages):
            if realtime:
                delay = t0 + k * period - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
            answered.clear()
            log.send_times[k] = time.perf_counter()
            await client.send_frames(frames[k * chunk:(k + 1) * chunk], seq=k * chunk)
            log.frames_sent += chunk
            if not realtime:
                try:
                    await asyncio.wait_for(answered.wait(), 5.0)
                except asyncio.TimeoutError:
                    pass  # a message that completes no window and gets no warming: go on
            now = time.perf_counter()
            if now >= next_status and not quiet:
                print(log.status_line(now - t0, len(frames)), flush=True)
                next_status += status_every_s
        try:
            await asyncio.wait_for(receive_task, 5.0)
        except asyncio.TimeoutError:
            pass
        if not quiet:
            print(log.status_line(time.perf_counter() - t0, len(frames)), flush=True)
    return log, ready.model_dump()


def write_csv(path: Path, log: ReplayLog, knee: np.ndarray, sample_rate_hz: float, notes: list[str]) -> None:
    """One row per forecast: seq, its time, latencies, and per horizon the forecast and the truth."""
    horizons = log.predictions[0].horizons_ms if log.predictions else []
    band = log.predictions[0].intervals[0].coverage if log.predictions and log.predictions[0].intervals else None
    with open(path, "w", newline="") as f:
        for note in notes:
            f.write(f"# {note}\n")
        writer = csv.writer(f)
        bounds = [f"{side}_{band:g}_{h:g}ms_deg" for side in ("lower", "upper") for h in horizons] if band else []
        writer.writerow(["seq", "time_s", "client_latency_ms", "server_total_ms",
                         *[f"forecast_{h:g}ms_deg" for h in horizons], *[f"true_{h:g}ms_deg" for h in horizons], *bounds])
        for p, latency in zip(log.predictions, log.latencies_ms):
            truth = []
            for h in horizons:
                index = p.seq + int(round(h * sample_rate_hz / 1000.0))
                truth.append(f"{knee[index]:.4f}" if index < len(knee) else "")
            limits = [f"{v:.4f}" for v in (*p.intervals[0].lower_deg, *p.intervals[0].upper_deg)] if band else []
            writer.writerow([p.seq, f"{p.seq / sample_rate_hz:.4f}", f"{latency:.3f}",
                             f"{p.latency_ms.total:.3f}",
                             *[f"{v:.4f}" for v in p.knee_angle_deg], *truth, *limits])


def errors_per_horizon(log: ReplayLog, knee: np.ndarray, sample_rate_hz: float) -> dict[float, float]:
    """Mean absolute error (deg) of each horizon over the forecasts whose target time is in the recording."""
    out = {}
    if not log.predictions:
        return out
    for i, h in enumerate(log.predictions[0].horizons_ms):
        shift = int(round(h * sample_rate_hz / 1000.0))
        pairs = [(p.knee_angle_deg[i], knee[p.seq + shift]) for p in log.predictions if p.seq + shift < len(knee)]
        if pairs:
            a = np.asarray(pairs, dtype=np.float64)
            out[h] = float(np.abs(a[:, 0] - a[:, 1]).mean())
    return out


def coverage_per_horizon(log: ReplayLog, knee: np.ndarray, sample_rate_hz: float) -> dict[float, float]:
    """The share of forecasts whose truth fell inside the interval they came with, per horizon (none
    when the session asked for no interval)."""
    out = {}
    if not log.predictions or not log.predictions[0].intervals:
        return out
    for i, h in enumerate(log.predictions[0].horizons_ms):
        shift = int(round(h * sample_rate_hz / 1000.0))
        inside = [p.intervals[0].lower_deg[i] <= knee[p.seq + shift] <= p.intervals[0].upper_deg[i]
                  for p in log.predictions if p.seq + shift < len(knee)]  # fmt: skip
        if inside:
            out[h] = float(np.mean(inside))
    return out


def busiest_span(knee: np.ndarray, sample_rate_hz: float, span_s: float, first: float) -> float:
    """Start time (s, >= `first`) of the `span_s` stretch where the knee moves most: a zoom that
    shows strides rather than quiet standing."""
    width, step = int(span_s * sample_rate_hz), int(0.25 * sample_rate_hz)
    starts = list(range(int(first * sample_rate_hz), max(int(first * sample_rate_hz) + 1, len(knee) - width), step))
    return max(starts, key=lambda s: float(np.std(knee[s:s + width]))) / sample_rate_hz


def plot(path: Path, log: ReplayLog, knee: np.ndarray, sample_rate_hz: float, title: str,
         max_horizons: int = 3, zoom_s: float = 3.0) -> None:
    """True knee angle against the forecasts, each drawn at the time it predicts; full run + a zoom."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(knee)) / sample_rate_hz
    horizons = log.predictions[0].horizons_ms if log.predictions else []
    chosen = list(range(len(horizons)))
    if len(chosen) > max_horizons:  # first, middle and last of the horizons served
        chosen = sorted({0, len(horizons) // 2, len(horizons) - 1})
    seqs = np.array([p.seq for p in log.predictions])
    values = np.array([p.knee_angle_deg for p in log.predictions]) if log.predictions else np.zeros((0, 0))
    band = log.predictions[0].intervals[0] if log.predictions and log.predictions[0].intervals else None
    if band:
        lower = np.array([p.intervals[0].lower_deg for p in log.predictions])
        upper = np.array([p.intervals[0].upper_deg for p in log.predictions])
    start = busiest_span(knee, sample_rate_hz, zoom_s, first=seqs[0] / sample_rate_hz if len(seqs) else 0.0)
    fig, axes = plt.subplots(2, 1, figsize=(12, 7))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for axis, (lo, hi) in zip(axes, [(0.0, t[-1] if len(t) else 1.0), (start, start + zoom_s)]):
        mask = (t >= lo) & (t <= hi)
        axis.plot(t[mask], knee[mask], color="black", linewidth=1.6, label="true knee angle")
        for n, i in enumerate(chosen):
            h = horizons[i]
            when = (seqs + h * sample_rate_hz / 1000.0) / sample_rate_hz
            keep = (when >= lo) & (when <= hi)
            color = colors[(n + 1) % len(colors)]
            axis.plot(when[keep], values[keep, i], color=color, linewidth=1.0,
                      marker="." if hi - lo <= zoom_s else None, markersize=3,
                      label=f"forecast {h:g} ms ahead (drawn at the time it predicts)")
            if band:
                axis.fill_between(when[keep], lower[keep, i], upper[keep, i], color=color, alpha=0.15, linewidth=0,
                                  label=f"its {band.coverage:.0%} interval")
        axis.set_xlim(lo, hi)
        axis.set_xlabel("time in recording, s")
        axis.set_ylabel("knee flexion, deg")
        axis.grid(True, alpha=0.3)
    axes[0].set_title(title, fontsize=10)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[1].set_title(f"zoom: the {zoom_s:g} s with the most knee motion", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plotting_available() -> bool:
    """Whether matplotlib imports here (the `tools` extra); checked before streaming, not after."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def replay(recording: str, url: str, out_dir: Path, *, realtime: bool = True, fmt: str | None = None,
           trial: str | None = None, seconds: float | None = None, fill_missing: str | None = None,
           chunk: int | None = None, stride: int = 10, horizons_ms: list[float] | None = None,
           encoding: str = "binary", token: str | None = None, seed: int = 0, interval: float | None = 0.9,
           quiet: bool = False) -> dict:
    """Load, map channels, stream, write `forecasts.csv` and `forecasts.png` (when matplotlib is
    installed); returns a summary. `interval`: the coverage of the band drawn around each forecast,
    when the model's manifest calibrated it (None: no band)."""
    from kneecast.clients.http import models

    loaded = load_recording(recording, fmt=fmt, trial=trial, seconds=seconds, seed=seed)
    manifest = models(url, token=token)[0]["manifest"]
    model_channels = [c["name"] for c in manifest["channels"]]
    if abs(loaded.sample_rate_hz - manifest["sample_rate_hz"]) > 1e-6:
        raise ValueError(f"recording {loaded.name!r} is at {loaded.sample_rate_hz:g} Hz, the model at "
                         f"{manifest['sample_rate_hz']:g} Hz")
    frames, filled, dropped = map_channels(loaded, model_channels, fill_missing)
    knee = loaded.target
    notes = [f"recording: {recording} (trial {loaded.name}, subject {loaded.subject}, {loaded.duration_s:.1f} s at "
             f"{loaded.sample_rate_hz:g} Hz, {loaded.schema.n_channels} channels)",
             f"server: {url}, model {manifest['name']} v{manifest['version']}, {'real-time' if realtime else 'lock-step fast'}"]
    if filled:
        notes.append(f"WARNING: {len(filled)} of {len(model_channels)} model channels missing from the recording, "
                     f"streamed as 0.0: {', '.join(filled)}")
    if dropped:
        notes.append(f"recording channels the model does not read (not sent): {', '.join(dropped)}")
    calibrated = (manifest.get("intervals") or {}).get("half_width_deg", {})
    coverage = interval if interval is not None and f"{interval:g}" in calibrated else None
    if interval is not None and coverage is None:
        notes.append(f"no {interval:g} interval: the model calibrated {', '.join(calibrated) or 'none'}")
    can_plot = plotting_available()
    if not quiet:
        for note in notes:
            print(note, flush=True)
        if not can_plot:
            print("note: matplotlib is not installed, so forecasts.csv only, no forecasts.png "
                  "(pip install 'kneecast[tools]' for the plot)", flush=True)
    log, ready = asyncio.run(stream(url, frames, realtime=realtime, chunk=chunk or stride, stride=stride,
                                    horizons_ms=horizons_ms, encoding=encoding, token=token,
                                    intervals=[coverage] if coverage else None, quiet=quiet))
    if not log.predictions:
        raise RuntimeError(f"no forecasts came back from {url} (errors: {log.errors or 'none'}); "
                           f"the recording has {len(frames)} frames, a window needs {ready.get('seq_len')}")
    out_dir.mkdir(parents=True, exist_ok=True)
    mae = errors_per_horizon(log, knee, loaded.sample_rate_hz)
    notes.append("MAE per horizon (deg): " + ", ".join(f"{h:g} ms {e:.2f}" for h, e in mae.items()))
    results = [notes[-1]]
    covered = coverage_per_horizon(log, knee, loaded.sample_rate_hz)
    if covered:
        notes.append(f"{coverage:.0%} interval, share of truths inside: " + ", ".join(f"{h:g} ms {c:.1%}" for h, c in covered.items()))
        results.append(notes[-1])
    write_csv(out_dir / "forecasts.csv", log, knee, loaded.sample_rate_hz, notes)
    title = (f"{manifest['name']} v{manifest['version']} on {loaded.name} ({recording})"
             + (f"\n{len(filled)} of {len(model_channels)} channels missing, streamed as 0.0" if filled else "")
             + "\nMAE " + ", ".join(f"{h:g} ms: {e:.2f} deg" for h, e in mae.items()))
    if can_plot:
        plot(out_dir / "forecasts.png", log, knee, loaded.sample_rate_hz, title)
    lat = np.asarray(log.latencies_ms)
    summary = {"recording": recording, "trial": loaded.name, "frames": int(len(frames)),
               "forecasts": len(log.predictions), "stale_replaced": log.stale, "errors": log.errors,
               "latency_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))},
               "mae_deg": {f"{h:g}": e for h, e in mae.items()}, "filled_channels": filled,
               "interval": {"coverage": coverage, "observed": {f"{h:g}": c for h, c in covered.items()}} if covered else None,
               "csv": str(out_dir / "forecasts.csv"), "png": str(out_dir / "forecasts.png") if can_plot else None}
    if not quiet:
        print("\n".join(results))
        print(f"wrote {summary['csv']}" + (f" and {summary['png']}" if can_plot else ""))
    return summary
