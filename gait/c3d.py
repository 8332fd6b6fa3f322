"""C3D motion-capture recordings as Trials, for any lab: a format file says which label is which channel.

A C3D format (gait/format.py reads it; `gait/formats/biomechzoo.json` is one) maps each schema channel to
an analog label (`{"analog": "EMG1.v"}`) or a point label and component (`{"point": "RKneeAngles",
"component": "x"}`). Labels may hold `{side}`; with `"sides": ["L", "R"]` each file gives one Trial per
side, named `<file stem>_<side>`. The loader knows no data set's labels, names, rates or thresholds.

Units come from the file (ANALOG:UNITS; for points POINT:ANGLE_UNITS when the label is one of
POINT:ANGLES, else POINT:UNITS) and are converted to the schema channel's unit (V/mV/uV, rad/deg,
m/cm/mm); a channel's `"unit"` in the format replaces a missing or wrong one in the file.

Clock. Every signal is put onto the schema's `sample_rate_hz`, causally, from whatever rates the file
has. Sample j of a signal at rate r is at j / r (analogs and points start together in a C3D file).
- A slower signal (a 100-150 Hz knee angle) is held: at each clock tick the newest sample at or before
  it (`gait.alignment.sample_and_hold`), as a live stream has it. Interpolating would pull the ticks
  between two samples toward the next one: look-ahead.
- A faster signal (EMG at 1500-2000 Hz on a 1 kHz clock) is first low-passed by a causal FIR (Hamming-
  windowed sinc, cutoff `ANTIALIAS_CUTOFF` x the clock rate, the first sample repeated before the start)
  so that what lies above the clock's Nyquist frequency does not fold into the band, then held.
- A signal at the clock rate is taken as it is.
The clock ends at the last tick that every signal has reached: no extrapolation.

Disconnected electrodes (the schema's `emg` channels). An unconnected input reads noise far below a
muscle's level; a Trial with any such channel is skipped with the reason, not zero-filled (a model fed
a flat line where it learned a muscle would forecast from noise). The format's `disconnected` rule:
- `{"rule": "relative", "ratio": 0.05}` (the default): a channel whose standard deviation is below
  `ratio` x the set's reference level for that channel (the 75th percentile over every file and side
  read together), or flat. The unit of the file does not matter.
- `{"rule": "absolute", "min_std": 5.0}`: below `min_std`, in the schema channel's unit.
- `{"rule": "none"}`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kneecast.gait.alignment import sample_and_hold
from kneecast.gait.format import SubjectRule, load_format
from kneecast.gait.recording import Trial
from kneecast.gait.schema import ChannelSchema
from kneecast.gait.transforms import _sinc_lowpass

ANTIALIAS_CUTOFF = 0.45  # x the clock rate: below its Nyquist frequency (0.5 x)
FLAT_STD = 1e-12
COMPONENTS = {"x": 0, "y": 1, "z": 2}
DISCONNECTED_RULES = {"relative": "ratio", "absolute": "min_std", "none": None}
# unit -> (quantity, factor to that quantity's base unit)
UNITS = {
    "V": ("voltage", 1.0), "v": ("voltage", 1.0), "mV": ("voltage", 1e-3), "mv": ("voltage", 1e-3),
    "uV": ("voltage", 1e-6), "µV": ("voltage", 1e-6), "μV": ("voltage", 1e-6),
    "deg": ("angle", 1.0), "degree": ("angle", 1.0), "degrees": ("angle", 1.0), "rad": ("angle", 180.0 / np.pi),
    "m": ("length", 1.0), "cm": ("length", 1e-2), "mm": ("length", 1e-3),
    "N": ("force", 1.0), "Nmm": ("moment", 1e-3), "Nm": ("moment", 1.0),
}
# POINT:<group> lists labels whose unit is POINT:<unit key> instead of POINT:UNITS
POINT_UNIT_GROUPS = {"ANGLES": "ANGLE_UNITS", "FORCES": "FORCE_UNITS", "MOMENTS": "MOMENT_UNITS",
                     "POWERS": "POWER_UNITS", "SCALARS": "SCALAR_UNITS"}


@dataclass(frozen=True)
class C3DFormat:
    """How one lab's C3D files map onto a channel schema (see the module docstring)."""

    schema: str  # a bundled schema name or a SCHEMA.json path (relative to the format file)
    channels: dict[str, dict]  # schema channel -> {"analog": label} | {"point": label, "component": "x"}, + "unit"
    knee_flexion: str = "positive"  # the sign of flexion of the file's knee signal
    sides: tuple[str, ...] = ()  # values of {side} in the labels: one Trial per side
    subject: str | None = None  # which person each file is (gait/format.py)
    disconnected: dict = field(default_factory=lambda: {"rule": "relative", "ratio": 0.05})
    format: str = "c3d"
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.knee_flexion not in ("positive", "negative"):
            raise ValueError(f"knee_flexion must be 'positive' or 'negative', got {self.knee_flexion!r}")
        object.__setattr__(self, "sides", tuple(self.sides))
        for name, source in self.channels.items():
            if not isinstance(source, dict) or len({"analog", "point"} & set(source)) != 1:
                raise ValueError(f"channel {name!r}: give exactly one of \"analog\" or \"point\" (a C3D label), got {source!r}")
            unknown = sorted(set(source) - {"analog", "point", "component", "unit"})
            if unknown:
                raise ValueError(f"channel {name!r}: unknown keys {unknown} (known: analog, point, component, unit)")
            if "point" in source and source.get("component", "x") not in COMPONENTS:
                raise ValueError(f"channel {name!r}: component must be x, y or z, got {source['component']!r}")
            if "analog" in source and "component" in source:
                raise ValueError(f"channel {name!r}: an analog label has no component")
            if "unit" in source and source["unit"] not in UNITS:
                raise ValueError(f"channel {name!r}: unit {source['unit']!r} is not known (known: {', '.join(UNITS)})")
            label = source.get("analog", source.get("point"))
            if "{side}" in label and not self.sides:
                raise ValueError(f"channel {name!r}: label {label!r} holds {{side}} but the format gives no \"sides\"")
        rule = self.disconnected.get("rule")
        if rule not in DISCONNECTED_RULES:
            raise ValueError(f"disconnected: rule must be one of {', '.join(DISCONNECTED_RULES)}, got {rule!r}")
        threshold = DISCONNECTED_RULES[rule]
        allowed = {"rule"} | ({threshold} if threshold else set())
        if set(self.disconnected) - allowed or (threshold and not isinstance(self.disconnected.get(threshold), (int, float))):
            raise ValueError(f"disconnected: the {rule!r} rule takes {sorted(allowed)} (a number for {threshold!r}), "
                             f"got {self.disconnected}")

    @classmethod
    def load(cls, name_or_path: str | Path, **overrides) -> "C3DFormat":
        fmt = load_format(name_or_path, **overrides)
        if not isinstance(fmt, cls):
            raise ValueError(f"{name_or_path}: a {fmt.format} format, not one for C3D files")
        return fmt


@dataclass(frozen=True)
class Skipped:
    path: Path
    side: str | None  # None: the whole file
    reason: str


def convert(values: np.ndarray, unit: str, to: str, where: str) -> np.ndarray:
    """`values` in `unit` expressed in `to`; ValueError naming `where` when they are not the same quantity."""
    if unit == to:
        return values
    if unit not in UNITS or to not in UNITS or UNITS[unit][0] != UNITS[to][0]:
        raise ValueError(f"{where}: unit {unit!r} cannot be converted to the schema's {to!r} "
                         f"(known units: {', '.join(UNITS)}); set \"unit\" for the channel in the format if the file's is wrong")
    return values * (UNITS[unit][1] / UNITS[to][1])


def on_clock(values: np.ndarray, rate_hz: float, clock_hz: float, n_ticks: int) -> np.ndarray:
    """One signal sampled at `rate_hz` (sample j at j / rate) on the first `n_ticks` ticks of a
    `clock_hz` clock, causally: taken as it is, held, or low-passed (causal FIR) and held."""
    values = np.asarray(values, np.float64)
    if rate_hz == clock_hz:
        return values[:n_ticks]
    if rate_hz > clock_hz:
        ratio = rate_hz / clock_hz
        taps = _sinc_lowpass(ANTIALIAS_CUTOFF * clock_hz, 2 * round(4 * ratio) + 1, rate_hz)
        padded = np.concatenate([np.full(len(taps) - 1, values[0]), values])
        values = np.convolve(padded, taps, mode="valid")  # output j uses samples j-(taps-1)..j only
    return sample_and_hold(np.arange(n_ticks) / clock_hz, np.arange(len(values)) / rate_hz, values)


def n_ticks(lengths_rates: list[tuple[int, float]], clock_hz: float) -> int:
    """Clock ticks up to the last one every signal has reached (its last sample at (n - 1) / rate)."""
    return min(int(np.floor(((n - 1) / rate) * clock_hz)) + 1 for n, rate in lengths_rates)


class C3DFile:
    """One C3D file's labels, rates, units and signals, read once."""

    def __init__(self, path: Path):
        import ezc3d  # the train extra; the serving install never loads recordings

        try:
            c3d = ezc3d.c3d(str(path))
        except Exception as error:  # ezc3d raises bare RuntimeErrors on a broken file
            raise ValueError(f"{path}: not a readable C3D file ({error})") from None
        self.path, params, data = path, c3d["parameters"], c3d["data"]
        analog, point = params.get("ANALOG", {}), params.get("POINT", {})
        self.analog_labels = [s.strip() for s in analog.get("LABELS", {}).get("value", [])]
        self.point_labels = [s.strip() for s in point.get("LABELS", {}).get("value", [])]
        self.analog_rate = float(analog["RATE"]["value"][0]) if self.analog_labels else None
        self.point_rate = float(point["RATE"]["value"][0]) if self.point_labels else None
        units = [s.strip() for s in analog.get("UNITS", {}).get("value", [])]
        self.analog_units = units + [""] * (len(self.analog_labels) - len(units))
        default = (point.get("UNITS", {}).get("value") or [""])[0].strip()
        self.point_units = {label: default for label in self.point_labels}
        for group, unit_key in POINT_UNIT_GROUPS.items():
            unit = (point.get(unit_key, {}).get("value") or [""])[0].strip()
            for label in point.get(group, {}).get("value", []):
                if label.strip() in self.point_units and unit:
                    self.point_units[label.strip()] = unit
        self.analogs, self.points = data["analogs"][0], data["points"]  # [n_analog, T_a], [4, n_points, T_p]

    def signal(self, name: str, source: dict, side: str | None) -> tuple[np.ndarray, float, str]:
        """(values, rate, unit) of a schema channel's source; ValueError listing the labels there are."""
        kind = "analog" if "analog" in source else "point"
        label = source[kind].format(side=side) if side is not None else source[kind]
        labels = self.analog_labels if kind == "analog" else self.point_labels
        if label not in labels:
            raise ValueError(f"{self.path}: channel {name!r} needs {kind} label {label!r}, which the file lacks; "
                             f"its {kind} labels: {labels}")
        i = labels.index(label)
        if kind == "analog":
            values, rate, unit = self.analogs[i], self.analog_rate, self.analog_units[i]
        else:
            values, rate = self.points[COMPONENTS[source.get("component", "x")], i], self.point_rate
            unit = self.point_units[label]
        unit = source.get("unit") or unit
        if not unit:
            raise ValueError(f"{self.path}: {kind} {label!r} has no unit in the file; set \"unit\" for channel {name!r} in the format")
        return values, rate, unit


def _read(path: Path, fmt: C3DFormat, schema: ChannelSchema, subject: str, mode: str) -> list[tuple[Trial, dict]]:
    """The Trials of one file (one per side) with each EMG channel's standard deviation, before the
    disconnected rule: the relative rule needs every file's levels first."""
    missing = [c for c in schema.names if c not in fmt.channels]
    if missing:
        raise ValueError(f"format for {path}: schema {schema.name!r} channels {missing} are not mapped to C3D labels")
    file, clock = C3DFile(path), schema.sample_rate_hz
    out = []
    for side in fmt.sides or (None,):
        signals = {c.name: file.signal(c.name, fmt.channels[c.name], side) for c in schema.channels}
        ticks = n_ticks([(len(v), rate) for v, rate, _ in signals.values()], clock)
        columns = []
        for c in schema.channels:
            values, rate, unit = signals[c.name]
            where = f"{path}: channel {c.name!r} ({unit} in the file)"
            columns.append(on_clock(convert(np.asarray(values, np.float64), unit, c.unit, where), rate, clock, ticks))
        data = np.stack(columns, axis=1).astype(np.float32)
        if fmt.knee_flexion != schema.knee_flexion:
            data[:, schema.target_index] *= -1.0
        notes = {"file": path.name, "point_rate_hz": file.point_rate, "analog_rate_hz": file.analog_rate}
        name = path.stem if side is None else f"{path.stem}_{side}"
        trial = Trial(data, schema, subject=subject, mode=mode, name=name, sample_rate_hz=clock,
                      notes={"side": side, **notes} if side is not None else notes)
        levels = {c.name: float(data[:, k].std()) for k, c in enumerate(schema.channels) if c.group == "emg"}
        out.append((trial, levels))
    return out


def _disconnected(fmt: C3DFormat, schema: ChannelSchema, read: list[tuple[Trial, dict]]) -> list[list[str]]:
    """For each Trial, its EMG channels that the format's rule finds not connected, each with why."""
    rule = fmt.disconnected["rule"]
    if rule == "none":
        return [[] for _ in read]
    unit = {c.name: c.unit for c in schema.channels}
    if rule == "absolute":
        floor = {name: float(fmt.disconnected["min_std"]) for name in unit}
    else:
        levels = {name: [lv[name] for _, lv in read] for name in (read[0][1] if read else {})}
        floor = {name: fmt.disconnected["ratio"] * float(np.percentile(v, 75)) for name, v in levels.items()}
    found = []
    for trial, lv in read:
        found.append([f"{fmt.channels[name].get('analog', fmt.channels[name].get('point')).format(side=trial.notes.get('side'))} "
                      f"(std {std:.3g} {unit[name]})" for name, std in lv.items() if std <= FLAT_STD or std < floor[name]])
    return found


def _describe(fmt: C3DFormat, schema: ChannelSchema) -> str:
    rule = fmt.disconnected["rule"]
    if rule == "absolute":
        return f"< {fmt.disconnected['min_std']:g} {schema.by_group('emg')[0].unit if schema.by_group('emg') else ''} std".strip()
    return f"< {fmt.disconnected['ratio']:g} x the set's 75th-percentile std, or flat"


def scan_c3d(paths: list[Path], fmt: C3DFormat | str | Path, schema: ChannelSchema | str | None = None
             ) -> tuple[list[Trial], list[Skipped]]:
    """Every usable Trial of every file, and every file or side skipped with its reason. `schema`
    replaces the format's."""
    fmt = fmt if isinstance(fmt, C3DFormat) else C3DFormat.load(fmt)
    schema = schema if isinstance(schema, ChannelSchema) else ChannelSchema.load(schema or fmt.schema)
    paths = sorted(Path(p) for p in paths)
    assigned, passed = SubjectRule(fmt.subject).assign(paths, default_mode="c3d")
    skipped = [Skipped(p, None, why) for p, why in passed.items()]
    read = [(path, got) for path, (subject, mode) in assigned.items() for got in _read(path, fmt, schema, subject, mode)]
    trials = []
    for (path, (trial, _)), unconnected in zip(read, _disconnected(fmt, schema, [got for _, got in read])):
        side = trial.notes.get("side")
        if unconnected:
            skipped.append(Skipped(path, side, f"EMG not connected: {', '.join(unconnected)} {_describe(fmt, schema)}"))
        elif not np.isfinite(trial.data).all():
            row, col = map(int, np.argwhere(~np.isfinite(trial.data))[0])
            skipped.append(Skipped(path, side, f"non-finite {schema.names[col]!r} at frame {row}"))
        else:
            trials.append(trial)
    skipped.sort(key=lambda s: (s.path.name, s.side or ""))
    return trials, skipped


def describe_skipped(skipped: list[Skipped]) -> str:
    """Each skipped file or side with its reason; files skipped for one same reason are listed once."""
    by_reason: dict[str, list[str]] = {}
    for s in skipped:
        by_reason.setdefault(s.reason, []).append(f"{s.path.name}{'/' + s.side if s.side else ''}")
    return "; ".join(f"{', '.join(names)}: {reason}" if len(names) > 1 else f"{names[0]}: {reason}"
                     for reason, names in by_reason.items())


def load_c3d(paths: list[Path], fmt: C3DFormat | str | Path, schema: ChannelSchema | str | None = None) -> list[Trial]:
    """Trials from C3D files of one format (a bundled name, a path or a C3DFormat); skipped files and
    sides are warned about, each with why; no usable Trial at all is an error listing them."""
    trials, skipped = scan_c3d(paths, fmt, schema)
    if skipped:
        warnings.warn(f"{len(skipped)} C3D file(s)/side(s) skipped: {describe_skipped(skipped)}", stacklevel=2)
    if not trials:
        raise ValueError(f"no usable trial in {len(paths)} C3D file(s): {describe_skipped(skipped)}")
    return trials
