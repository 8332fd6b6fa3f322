"""Loader for the Camargo et al. (2021) lower-limb release: `ABxx/<date>/<mode>/<sensor>/<trial>.<mat|csv>`.

Each sensor file is one table whose first column `Header` is absolute time in seconds. The published
`.mat` files hold a MATLAB *table* named `data` (read with the `mat-io` package, which scipy cannot do);
the `.csv` form is what MATLAB's `writetable` makes of them (and what `kneecast synth` writes). The IMU
(200 Hz) is put onto the 1 kHz EMG/goniometer Header clock by sample-and-hold (the newest IMU sample at
or before each frame; the paper interpolated linearly, which looks up to 5 ms ahead), and
every trial is cropped to the span all its sensors cover.

The knee sign is stated, never guessed: `knee_flexion="positive"` (default; what `kneecast synth`
writes) or `"negative"` (e.g. OpenSim IK angles) is converted to the schema's convention.

Aligning a full-release trial costs seconds, so each aligned array is cached as `.npy`, keyed by the
source files' paths, sizes and mtimes, the schema and the sign convention: a change to any of them
invalidates it.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from kneecast.gait.alignment import sample_and_hold
from kneecast.gait.recording import Trial
from kneecast.gait.schema import KNEE_FLEXION_POSITIVE, ChannelSchema, paper_schema

log = logging.getLogger(__name__)
EXTENSIONS = (".mat", ".csv")
TIME_COLUMN = "Header"


def read_table(path: str | Path) -> tuple[list[str], np.ndarray]:
    """(column names, float64 values [n, c]) of one sensor table, `.mat` (MATLAB table) or `.csv`."""
    path = Path(path)
    if path.suffix.lower() == ".mat":
        import matio  # lazy: only the .mat form needs it

        try:
            contents = matio.load_from_mat(str(path))
        except Exception as error:  # mat-io raises various types for corrupt files
            raise ValueError(f"{path}: cannot read MATLAB file ({error})") from error
        table = contents.get("data")
        if table is None or not hasattr(table, "columns"):
            raise ValueError(f"{path}: expected a MATLAB table named 'data', found {sorted(contents)}")
        names = [str(c) for c in table.columns]
        try:
            values = table.to_numpy(dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: table has non-numeric columns ({error})") from error
        return names, values
    with open(path) as f:
        names = [n.strip().strip('"') for n in f.readline().strip().split(",")]
        body = f.read().splitlines()
    try:
        values = np.loadtxt(body, delimiter=",", dtype=np.float64, ndmin=2)
    except ValueError:
        # writetable writes NaN as an empty field: parse those as NaN so the NaN check can name the run.
        try:
            values = np.genfromtxt(body, delimiter=",", dtype=np.float64, ndmin=2)
        except ValueError as error:
            raise ValueError(f"{path}: malformed CSV ({error})") from None
    if values.size and values.shape[1] != len(names):
        raise ValueError(f"{path}: header names {len(names)} columns but rows have {values.shape[1]}")
    return names, values


def check_stream(header: np.ndarray, values: np.ndarray, names: list[str], where: str, time_name: str = TIME_COLUMN) -> None:
    """Refuse a stream whose clock goes backwards or whose channels have NaN runs, naming where."""
    if len(header) < 2:
        raise ValueError(f"{where}: only {len(header)} samples")
    steps = np.diff(header)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{where}: {time_name} is not strictly increasing at row {i + 1} "
                         f"({header[i]!r} -> {header[i + 1]!r}; {bad.size} such rows)")
    nan = np.isnan(values)
    if nan.any():
        column = int(np.flatnonzero(nan.any(axis=0))[0])
        rows = np.flatnonzero(nan[:, column])
        breaks = np.flatnonzero(np.diff(rows) != 1)
        end = rows[breaks[0]] if breaks.size else rows[-1]
        raise ValueError(f"{where}: column {names[column]!r} has a NaN run at rows {rows[0]}..{end} "
                         f"({rows.size} NaN samples in that column); fill or cut them before loading")


def align_streams(streams: dict, schema: ChannelSchema, where: str = "trial", sources: dict | None = None) -> np.ndarray:
    """Put sensor streams on the schema clock: float32 [T, C] in schema order.

    `streams` maps sensor group -> (header [n], values [n, c], column names). The clock is the Header
    of the first group sampled at the schema rate (EMG/GON for Camargo); other streams are held onto it
    (`sample_and_hold`: causal), and the result is cropped to the time span every stream covers. `sources`
    (group -> file name) makes errors name the file.
    """
    sources = sources or {}
    needed = list(dict.fromkeys(c.group for c in schema.channels))
    missing = [g for g in needed if g not in streams]
    if missing:
        raise ValueError(f"{where}: no {missing} sensor data, but schema {schema.name!r} needs "
                         f"{[c.name for c in schema.channels if c.group in missing]}")
    arrays = {}
    for group in needed:
        header, values, names = streams[group]
        arrays[group] = header, values, names = np.asarray(header), np.asarray(values), list(names)
        check_stream(header, values, names, sources.get(group, f"{where} [{group}]"))
    start = max(h[0] for h, _, _ in arrays.values())
    stop = min(h[-1] for h, _, _ in arrays.values())
    if stop <= start:
        spans = {g: (float(h[0]), float(h[-1])) for g, (h, _, _) in arrays.items()}
        raise ValueError(f"{where}: sensor clocks do not overlap {spans}")
    clock_group = next((c.group for c in schema.channels if c.rate_hz == schema.sample_rate_hz), None)
    if clock_group is None:
        clock = np.arange(start, stop, 1.0 / schema.sample_rate_hz)
    else:
        header = arrays[clock_group][0]
        first, last = np.searchsorted(header, start), np.searchsorted(header, stop, side="right")
        clock = header[first:last]
    out = np.empty((len(clock), schema.n_channels), np.float32)
    for k, channel in enumerate(schema.channels):
        header, values, names = arrays[channel.group]
        lowered = [n.lower() for n in names]
        if channel.name.lower() not in lowered:
            raise ValueError(f"{sources.get(channel.group, f'{where} [{channel.group}]')}: missing column "
                             f"{channel.name!r} (has {names})")
        column = values[:, lowered.index(channel.name.lower())]
        out[:, k] = column[first:last] if channel.group == clock_group else sample_and_hold(clock, header, column)
    return out


def _find_trials(mode_dir: Path, groups: list[str]) -> dict[str, dict[str, Path]]:
    """trial name (lower case) -> {group: file}; sensor folders and trial names matched case-insensitively."""
    folders = {p.name.lower(): p for p in mode_dir.iterdir() if p.is_dir()}
    if not folders.keys() & set(groups):  # not a mode folder at all (the release has e.g. osimxml/)
        log.debug("skipping %s: none of the sensor folders %s", mode_dir, groups)
        return {}
    files: dict[str, dict[str, Path]] = {}
    for group in groups:
        folder = folders.get(group)
        if folder is None:
            raise FileNotFoundError(f"{mode_dir}: missing sensor folder {group!r} (has {sorted(folders)})")
        for path in sorted(folder.iterdir()):
            if path.suffix.lower() in EXTENSIONS:
                files.setdefault(path.stem.lower(), {}).setdefault(group, path)  # both forms present: .csv (sorted first) wins
    for trial, by_group in files.items():
        for group in groups:
            if group not in by_group:
                raise FileNotFoundError(f"{folders[group]}: missing file for trial {trial!r} "
                                        f"(present in {sorted(by_group)})")
    return files


def _cache_key(paths: list[Path], schema: ChannelSchema, knee_flexion: str) -> str:
    stats = [(str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns) for p in paths]
    blob = json.dumps({"files": stats, "schema": schema.to_dict(), "knee_flexion": knee_flexion}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def load_trial(files: dict[str, Path], schema: ChannelSchema, knee_flexion: str = KNEE_FLEXION_POSITIVE,
               where: str = "trial") -> np.ndarray:
    """Read and align one trial's sensor files ({group: path}) into float32 [T, C]."""
    if knee_flexion not in ("positive", "negative"):
        raise ValueError(f"knee_flexion must be 'positive' or 'negative', got {knee_flexion!r}")
    streams = {}
    for group, path in files.items():
        names, values = read_table(path)
        lowered = [n.lower() for n in names]
        if TIME_COLUMN.lower() not in lowered:
            raise ValueError(f"{path}: missing time column {TIME_COLUMN!r} (has {names})")
        t = lowered.index(TIME_COLUMN.lower())
        streams[group] = (values[:, t], values, names)
    data = align_streams(streams, schema, where, sources={g: str(p) for g, p in files.items()})
    if knee_flexion != schema.knee_flexion:
        data[:, schema.target_index] *= -1.0
    return data


def load_camargo(root: str | Path, schema: ChannelSchema | None = None, subjects: list[str] | None = None,
                 modes: list[str] | None = None, cache_dir: str | Path | None = None,
                 knee_flexion: str = KNEE_FLEXION_POSITIVE) -> list[Trial]:
    """Every trial under `root` (optionally only some subjects / modes), aligned, as Trials."""
    root = Path(root)
    schema = schema or paper_schema()
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such data directory")
    groups = list(dict.fromkeys(c.group for c in schema.channels))
    wanted_subjects = {s.lower() for s in subjects} if subjects else None
    wanted_modes = {m.lower() for m in modes} if modes else None
    cache = Path(cache_dir) if cache_dir else None
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
    trials = []
    for subject_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        if wanted_subjects is not None and subject_dir.name.lower() not in wanted_subjects:
            continue
        for date_dir in sorted(p for p in subject_dir.iterdir() if p.is_dir()):
            for mode_dir in sorted(p for p in date_dir.iterdir() if p.is_dir()):
                mode = mode_dir.name.lower()
                if wanted_modes is not None and mode not in wanted_modes:
                    continue
                for _, files in sorted(_find_trials(mode_dir, groups).items()):
                    name = files[groups[0]].stem
                    where = f"{subject_dir.name}/{date_dir.name}/{mode_dir.name}/{name}"
                    data = None
                    if cache:
                        key = _cache_key(list(files.values()), schema, knee_flexion)
                        cached = cache / f"{subject_dir.name}_{name}_{key}.npy"
                        if cached.exists():
                            data = np.load(cached)
                    if data is None:
                        data = load_trial(files, schema, knee_flexion, where)
                        if cache:
                            np.save(cached, data)
                    trials.append(Trial(data, schema, subject_dir.name, mode, name, schema.sample_rate_hz,
                                        notes={"files": {g: str(p) for g, p in files.items()}}))
    found = {t.subject.lower() for t in trials}
    missing = [s for s in subjects or [] if s.lower() not in found]
    if missing:
        raise FileNotFoundError(f"{root}: no trials for subjects {missing}")
    if not trials:
        raise FileNotFoundError(f"{root}: no Camargo trials found (expected ABxx/<date>/<mode>/<sensor>/<trial>.mat|csv)")
    log.info("loaded %d trials from %s", len(trials), root)
    return trials


def load_gait_signals(path: str | Path, side: str = "r", subject: str | None = None,
                      max_jump_deg: float = 20.0) -> list[Trial]:
    """The Camargo `gaitSignals.mat` excerpt (plain arrays `rknee`/`lknee`, 200 Hz IK knee angle,
    FLEXION NEGATIVE): concatenated swing segments, split where the angle jumps, one Trial each, on
    the `knee200` schema with flexion positive."""
    import re

    import scipy.io  # lazy: only this plain-array file needs it

    path = Path(path)
    contents = scipy.io.loadmat(str(path))
    key = f"{side}knee"
    if key not in contents:
        raise ValueError(f"{path}: no variable {key!r} (has {sorted(k for k in contents if not k.startswith('__'))})")
    knee = -np.asarray(contents[key], np.float64).ravel()  # IK flexion negative -> kneecast's positive
    check_stream(np.arange(len(knee), dtype=np.float64), knee[:, None], [key], str(path))
    schema = ChannelSchema.load("knee200")
    cuts = np.flatnonzero(np.abs(np.diff(knee)) > max_jump_deg) + 1
    found = re.search(r"AB\d\d", path.name)
    subject = subject or (found.group(0) if found else path.stem)
    return [Trial(part[:, None].astype(np.float32), schema, subject, "swing",
                  f"{path.stem}_{side}_{i:02d}", schema.sample_rate_hz, notes={"source": str(path), "segment": i})
            for i, part in enumerate(np.split(knee, cuts))]
