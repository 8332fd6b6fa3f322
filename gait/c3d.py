"""Vicon C3D recordings (the biomechZoo sample study) as Trials: EMG and the knee angle on one clock.

Mapping. Each schema channel is read from a C3D label with the leg's side filled in (`C3D_SOURCES`):
analog channels (EMG, volts in the file, mV in the Trial) and the x component of a point (Plug-in-Gait
`<side>KneeAngles`: x is flexion, positive, as kneecast's convention). One file gives one Trial per leg
whose EMG channels are all connected, named `<file stem>_<side>`.

Clock. The model's clock is the EMG clock (the schema's rate, 1 kHz): the service streams one frame
rate, and EMG is the fast signal. Points (100 Hz) start at the same time as the analogs in these files,
so point frame i is at i / point_rate and analog sample j at j / analog_rate. The points are put onto
the analog clock causally, by sample-and-hold (`gait.alignment.sample_and_hold`): at analog sample j
the newest point frame at or before it, as a live stream has it. Linear interpolation would pull each
of the 9 samples between two 100 Hz frames toward the next frame, up to 9 ms of the future. The
analog samples after the last point frame are dropped.

Disconnected channels are detected from the data: a raw EMG channel whose standard deviation is
below `CONNECTED_STD_MV` (5 mV; unconnected inputs read ~0.5 mV of noise, connected ones 8-300 mV)
is not connected. A leg with any schema EMG channel unconnected is skipped with a reason, not
zero-filled: a model fed a flat line where it learned a muscle would forecast from noise. Static
trials (standing) are skipped: only walking (`Straight_`, `Turn_`) is kept.

Subject: the code in the file name (`Turn_HC030A22.c3d` -> `HC030`), so splits keep a subject's
trials together.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kneecast.gait.alignment import sample_and_hold
from kneecast.gait.recording import Trial
from kneecast.gait.schema import ChannelSchema

DEFAULT_SCHEMA = "biomechzoo4emg"
CONNECTED_STD_MV = 5.0
WALKING_PREFIXES = {"Straight": "straight", "Turn": "turn"}
SIDES = ("L", "R")
# schema channel -> ("analog" | "point", C3D label with {side}); points contribute their x component.
C3D_SOURCES = {
    "rectusfemoris": ("analog", "{side} Rect"),
    "hamstrings": ("analog", "{side} Hams"),
    "gastrocnemius": ("analog", "{side} Gast"),
    "tibialisanterior": ("analog", "{side} Tib Ant"),
    "tibialisposterior": ("analog", "{side} Tib Post"),
    "knee_sagittal": ("point", "{side}KneeAngles"),
    "hip_sagittal": ("point", "{side}HipAngles"),
    "ankle_sagittal": ("point", "{side}AnkleAngles"),
}
_NAME = re.compile(r"^(?P<prefix>[A-Za-z]+)_(?P<subject>HC\d+)[A-Z]\d+$")
_ANALOG_SCALE = {"V": 1000.0, "mV": 1.0}  # C3D analog unit -> mV


@dataclass(frozen=True)
class Skipped:
    path: Path
    side: str | None  # None: the whole file
    reason: str


def subject_of(path: Path) -> tuple[str, str]:
    """(subject code, prefix) from a biomechZoo file name; ValueError naming the file otherwise."""
    match = _NAME.match(path.stem)
    if not match:
        raise ValueError(f"{path}: file name does not follow <Trial>_<HCnnn><session><nn>.c3d (e.g. Turn_HC030A22.c3d)")
    return match["subject"], match["prefix"]


def _channels(schema: ChannelSchema) -> dict[str, tuple[str, str]]:
    unknown = [n for n in schema.names if n not in C3D_SOURCES]
    if unknown:
        raise ValueError(f"schema {schema.name!r}: channel(s) {unknown} have no C3D source; known: {', '.join(C3D_SOURCES)}")
    return {n: C3D_SOURCES[n] for n in schema.names}


def read_c3d(path: Path, schema: ChannelSchema) -> tuple[list[Trial], list[Skipped]]:
    """The Trials of one walking C3D file (one per fully connected leg) and the legs skipped, with why."""
    import ezc3d  # the train extra; the serving install never loads recordings

    subject, prefix = subject_of(path)
    if prefix not in WALKING_PREFIXES:
        return [], [Skipped(path, None, f"{prefix} trial: only walking ({', '.join(WALKING_PREFIXES)}) is used")]
    c3d = ezc3d.c3d(str(path))
    params, data = c3d["parameters"], c3d["data"]
    analog_rate, point_rate = float(params["ANALOG"]["RATE"]["value"][0]), float(params["POINT"]["RATE"]["value"][0])
    if analog_rate != schema.sample_rate_hz:
        raise ValueError(f"{path}: analog rate {analog_rate} Hz, schema {schema.name!r} expects {schema.sample_rate_hz} Hz")
    analog_labels = [s.strip() for s in params["ANALOG"]["LABELS"]["value"]]
    analog_units = [s.strip() for s in params["ANALOG"]["UNITS"]["value"]]
    point_labels = [s.strip() for s in params["POINT"]["LABELS"]["value"]]
    analogs, points = data["analogs"][0], data["points"][0]  # [n_analog, T_a], [n_points, T_p] (x)
    n_points = points.shape[1]
    point_times = np.arange(n_points) / point_rate
    n_frames = min(analogs.shape[1], int(np.floor(point_times[-1] * analog_rate)) + 1)  # no extrapolation
    frame_times = np.arange(n_frames) / analog_rate

    trials, skipped = [], []
    for side in SIDES:
        columns, unconnected = [], []
        for name, (kind, label) in _channels(schema).items():
            label = label.format(side=side)
            labels = analog_labels if kind == "analog" else point_labels
            if label not in labels:
                raise ValueError(f"{path}: channel {name!r} needs {kind} {label!r}, not in the file's {kind} labels {labels}")
            i = labels.index(label)
            if kind == "point":
                columns.append(sample_and_hold(frame_times, point_times, points[i]))
                continue
            unit = analog_units[i]
            if unit not in _ANALOG_SCALE:
                raise ValueError(f"{path}: analog {label!r} has unit {unit!r}; known: {', '.join(_ANALOG_SCALE)}")
            column = analogs[i, :n_frames] * _ANALOG_SCALE[unit]
            if column.std() < CONNECTED_STD_MV:
                unconnected.append(f"{label} (std {column.std():.2f} mV)")
            columns.append(column)
        if unconnected:
            skipped.append(Skipped(path, side, f"EMG not connected: {', '.join(unconnected)} < {CONNECTED_STD_MV} mV std"))
            continue
        trial_data = np.stack(columns, axis=1).astype(np.float32)
        if not np.isfinite(trial_data).all():
            row, col = map(int, np.argwhere(~np.isfinite(trial_data))[0])
            skipped.append(Skipped(path, side, f"non-finite {schema.names[col]!r} at frame {row}"))
            continue
        trials.append(Trial(trial_data, schema, subject=subject, mode=WALKING_PREFIXES[prefix],
                            name=f"{path.stem}_{side}", sample_rate_hz=analog_rate,
                            notes={"side": side, "file": path.name, "point_rate_hz": point_rate}))
    return trials, skipped


def scan_c3d(paths: list[Path], schema: ChannelSchema | str | None = None) -> tuple[list[Trial], list[Skipped]]:
    """Every usable leg of every file, and every file or leg skipped with its reason."""
    schema = ChannelSchema.load(schema or DEFAULT_SCHEMA) if not isinstance(schema, ChannelSchema) else schema
    trials, skipped = [], []
    for path in sorted(Path(p) for p in paths):
        got, lost = read_c3d(path, schema)
        trials += got
        skipped += lost
    return trials, skipped


def load_c3d(paths: list[Path], schema: ChannelSchema | str | None = None) -> list[Trial]:
    """Trials from C3D files (a directory's files are a list of paths); skipped legs are warned about.

    `schema`: a ChannelSchema, a bundled schema name or a JSON path (default `biomechzoo4emg`)."""
    trials, skipped = scan_c3d(paths, schema)
    if skipped:
        warnings.warn(f"{len(skipped)} C3D file(s)/leg(s) skipped: "
                      + "; ".join(f"{s.path.name}{'/' + s.side if s.side else ''}: {s.reason}" for s in skipped), stacklevel=2)
    if not trials:
        raise ValueError(f"no usable trial in {len(paths)} C3D file(s): " + "; ".join(f"{s.path.name}: {s.reason}" for s in skipped))
    return trials
