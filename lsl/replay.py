"""`kneecast lsl-replay`: a recording as LSL outlets at its sensors' native rates, in real time.

One outlet per sensor group (EMG, goniometers, IMU). `synthetic` publishes the generator's raw
streams as its sensors record them (EMG and goniometers at 1 kHz, the IMU at 200 Hz, 2 ms behind);
a loaded recording (Camargo tree, UCI/generic text, C3D) publishes each group at its channels'
native rate from the schema, as every n-th frame of the loaded trial. The loaders interpolated the
slower sensors onto the EMG clock, so those frames are the sensor's own samples where its clock
starts with the EMG's (the biomechZoo knee at 100 Hz) and its values re-sampled at its own rate
otherwise (a Camargo IMU whose clock is offset). Each sample is pushed with its own LSL timestamp, the replay's start time plus its time
in the recording. An XDF file (LabRecorder's) is published stream by stream, as recorded.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .mapping import ChannelMap, Mapping, StreamMap

LSL_TYPES = {"emg": "EMG", "gon": "Goniometer", "imu": "IMU"}


@dataclass
class PublishedStream:
    """One sensor group as published: times in seconds from the replay's start, values in the schema's units."""

    name: str
    type: str
    source_id: str
    rate_hz: float
    channels: list[str]
    times: np.ndarray  # [n] float64
    values: np.ndarray  # [n, c] float32


@dataclass
class Recording:
    name: str
    streams: list[PublishedStream]
    target: str  # the forecast channel

    @property
    def duration_s(self) -> float:
        return max(float(s.times[-1]) for s in self.streams)

    def mapping(self, model: str | None = None) -> Mapping:
        """The mapping file `kneecast lsl` needs for these outlets (by name and source_id)."""
        return Mapping(model=model, streams=[
            StreamMap(name=s.name, type=s.type, source_id=s.source_id,
                      channels=[ChannelMap(index=i, channel=c) for i, c in enumerate(s.channels)])
            for s in self.streams])  # fmt: skip


def load_published(recording: str, *, prefix: str = "kneecast-replay", seconds: float | None = None, seed: int = 0,
                   trial: str | None = None, fmt: str | None = None) -> Recording:
    """RECORDING (`synthetic`, a Camargo tree or file, a UCI/generic text file, a .c3d or .xdf file) as published streams."""
    if recording == "synthetic":
        from kneecast.gait.synth import COLUMNS, RATES, simulate

        raw = next(simulate(subjects=1, minutes=max(seconds or 30.0, 1.0) / 60.0, seed=seed, modes=("levelground",)))
        origin = raw.streams["emg"][0][0]
        groups = [(group, RATES[group], list(COLUMNS[group]), raw.streams[group][0] - origin, raw.streams[group][1])
                  for group in ("emg", "gon", "imu")]  # fmt: skip
        name, target = raw.name, "knee_sagittal"
    elif Path(recording).suffix.lower() == ".xdf":
        return load_xdf(Path(recording), prefix, seconds)
    else:
        from kneecast.clients.replay import load_recording

        loaded = load_recording(recording, fmt=fmt, trial=trial)
        groups = trial_groups(loaded)
        name, target = loaded.name, loaded.schema.target
    streams = [PublishedStream(f"{prefix}-{group}", LSL_TYPES[group], f"{prefix}-{group}-{name}", float(rate), channels,
                               *cut(np.asarray(times, float), values, seconds))
               for group, rate, channels, times, values in groups]  # fmt: skip
    return Recording(name, streams, target)


def cut(times: np.ndarray, values, seconds: float | None) -> tuple[np.ndarray, np.ndarray]:
    keep = times <= seconds if seconds is not None else slice(None)
    return times[keep], np.asarray(values, np.float32)[keep]


def load_xdf(path: Path, prefix: str, seconds: float | None) -> Recording:
    """An XDF file (LabRecorder's) as published streams: every numeric stream with its own type, rate
    and channel labels, timestamps after pyxdf's clock synchronisation, time 0 at the first sample.
    The mapping written for it names the labels as channels: edit them into the model's."""
    import pyxdf

    loaded, _ = pyxdf.load_xdf(str(path))
    numeric = [s for s in loaded if s["info"]["channel_format"][0] != "string" and len(s["time_stamps"])]
    if not numeric:
        raise ValueError(f"{path}: no numeric stream with samples in this XDF file")
    origin = min(float(s["time_stamps"][0]) for s in numeric)
    streams = []
    for s in numeric:
        info, stamps = s["info"], np.asarray(s["time_stamps"], float)
        name = info["name"][0]
        rate = float(info["nominal_srate"][0]) or (len(stamps) - 1) / max(stamps[-1] - stamps[0], 1e-9)
        desc = (info.get("desc") or [None])[0] or {}
        described = ((desc.get("channels") or [None])[0] or {}).get("channel") or []
        labels = [c["label"][0] for c in described if c and c.get("label")]
        if len(labels) != int(info["channel_count"][0]):
            labels = [f"{name}:{i}" for i in range(int(info["channel_count"][0]))]
        source = (info.get("source_id") or [""])[0] or name
        streams.append(PublishedStream(f"{prefix}-{name}", info["type"][0], f"{prefix}-{source}", rate, labels,
                                       *cut(stamps - origin, s["time_series"], seconds)))  # fmt: skip
    target = "knee_sagittal" if any("knee_sagittal" in s.channels for s in streams) else ""
    return Recording(path.stem, streams, target)


def trial_groups(loaded) -> list[tuple]:
    """(group, rate, channels, times, values) per sensor group of a Trial on the schema clock: every n-th
    frame, n = schema rate / the group's native rate (1 when that is not a whole number)."""
    schema, rate = loaded.schema, loaded.sample_rate_hz
    groups = []
    for group in dict.fromkeys(c.group for c in schema.channels):
        members = [c for c in schema.channels if c.group == group]
        native = min(c.rate_hz for c in members)
        step = int(round(rate / native)) if native < rate and abs(rate / native - round(rate / native)) < 1e-9 else 1
        columns = [schema.index(c.name) for c in members]
        frames = np.arange(0, len(loaded.data), step)
        groups.append((group, rate / step, [c.name for c in members], frames / rate, loaded.data[frames][:, columns]))
    return groups


class Publisher:
    """The outlets of a Recording, pushed in real time from a thread: `start()` (optionally at a given
    LSL time), `wait()`, `stop()`."""

    def __init__(self, recording: Recording, tick_s: float = 0.001, loop: bool = False):
        import pylsl

        self.pylsl, self.recording, self.tick_s, self.loop = pylsl, recording, tick_s, loop
        self.outlets = []
        for s in recording.streams:
            info = pylsl.StreamInfo(s.name, s.type, len(s.channels), s.rate_hz, "float32", s.source_id)
            channels = info.desc().append_child("channels")
            for channel in s.channels:
                channels.append_child("channel").append_child_value("label", channel)
            self.outlets.append(pylsl.StreamOutlet(info))
        self.t0: float | None = None
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._run, name="kneecast-lsl-replay", daemon=True)

    def start(self, at: float | None = None) -> float:
        """Begin publishing; the recording's time 0 is LSL time `at` (default: the fastest stream's first
        sample instant 50 ms from now, so that a model clock at that rate has its ticks on the samples). Returns it."""
        fastest = max(s.rate_hz for s in self.recording.streams)
        self.t0 = np.ceil((self.pylsl.local_clock() + 0.05) * fastest) / fastest if at is None else at
        self.thread.start()
        return self.t0

    def _run(self) -> None:
        streams, sent = self.recording.streams, [0] * len(self.recording.streams)
        t0, clock = self.t0, self.pylsl.local_clock
        while not self.stopping.is_set():
            now = clock() - t0
            for k, (stream, outlet) in enumerate(zip(streams, self.outlets)):
                due = int(np.searchsorted(stream.times, now, side="right"))
                if due > sent[k]:
                    outlet.push_chunk(stream.values[sent[k]:due], (t0 + stream.times[sent[k]:due]).tolist())
                    sent[k] = due
            if all(n == len(s.times) for n, s in zip(sent, streams)):
                if not self.loop:
                    return
                t0, sent = t0 + self.recording.duration_s + 1.0 / max(s.rate_hz for s in streams), [0] * len(streams)
            time.sleep(self.tick_s)

    def wait(self, timeout: float | None = None) -> None:
        self.thread.join(timeout)

    def stop(self) -> None:
        self.stopping.set()
        if self.thread.is_alive():
            self.thread.join(5.0)
