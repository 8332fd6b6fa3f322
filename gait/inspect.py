"""What a user needs to write a format for their recordings: `kneecast data inspect FILE|DIR`.

For each C3D file: its analog and point labels with rates, units, duration and level (standard
deviation; flat and far-below-the-others channels flagged). For each delimited-text file: the delimiter,
header lines and column names found, each column's level and, when a column repeats each value for k
rows, the slower rate it was stored from (it must be held at its true samples, not read as it is).
From that, a format skeleton and a schema skeleton to fill in: labels that look like EMG (a voltage)
become `emg` channels, knee angles the target, `L`/`R` label pairs become `{side}` labels with
`"sides"`. Nothing is guessed silently: what a user must check is said in the format's description.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kneecast.gait.c3d import UNITS, C3DFile
from kneecast.gait.generic import TEXT_SUFFIXES, split_fields

LOW_RATIO = 0.1  # a channel below 10% of the median level of its kind is flagged (likely not connected)
DELIMITERS = {"\t": "tab", ",": "comma", ";": "semicolon", None: "whitespace"}


@dataclass
class Channel:
    label: str
    kind: str  # "analog" | "point" | "column"
    rate_hz: float | None
    unit: str
    std: float
    flags: list[str] = field(default_factory=list)
    held_rows: int = 1  # text: each value repeats this many rows (stored up-sampled from a slower rate)
    note: str = ""  # text: the column's name as the file's header describes it

    def row(self) -> str:
        rate = f"{self.rate_hz:g} Hz" if self.rate_hz else "? Hz"
        held = f", repeats each value ~{self.held_rows} rows" if self.held_rows > 1 else ""
        label = f"{self.label} ({self.note})" if self.note else self.label
        return f"  {self.kind:6s} {label!r:28s} {rate:>9s} {self.unit or '-':>5s}  std {self.std:.4g}{held}" + (
            f"  [{', '.join(self.flags)}]" if self.flags else "")


@dataclass
class FileReport:
    path: Path
    family: str  # "c3d" | "text"
    duration_s: float | None
    channels: list[Channel]
    text: dict = field(default_factory=dict)  # delimiter, header_lines, names_line, rows

    def render(self) -> str:
        head = f"{self.path}: {self.family}"
        if self.duration_s is not None:
            head += f", {self.duration_s:.2f} s"
        if self.text:
            head += (f", {self.text['rows']} rows, delimiter {DELIMITERS[self.text['delimiter']]}, "
                     f"{self.text['header_lines']} header line(s)")
        return "\n".join([head, *(c.row() for c in self.channels)])


def _flag(channels: list[Channel]) -> None:
    """Flat channels, and channels far below the median level of their kind and unit."""
    groups: dict[tuple, list[Channel]] = {}
    for c in channels:
        groups.setdefault((c.kind, c.unit), []).append(c)
    for group in groups.values():
        median = float(np.median([c.std for c in group]))
        for c in group:
            if c.std <= 1e-12:
                c.flags.append("flat")
            elif len(group) > 2 and c.std < LOW_RATIO * median:
                c.flags.append(f"below {LOW_RATIO:.0%} of its kind's median level: not connected?")


def _channel(label: str, kind: str, rate: float | None, unit: str, values: np.ndarray) -> Channel:
    finite = np.isfinite(values)
    channel = Channel(label, kind, rate, unit, float(values[finite].std()) if finite.any() else 0.0)
    if not finite.all():
        channel.flags.append(f"{(~finite).mean():.0%} not a number (gaps)")
    return channel


def inspect_c3d(path: Path) -> FileReport:
    file = C3DFile(path)
    channels = [_channel(label, "analog", file.analog_rate, unit, file.analogs[i])
                for i, (label, unit) in enumerate(zip(file.analog_labels, file.analog_units))]
    channels += [_channel(label, "point", file.point_rate, file.point_units[label], file.points[0, i])
                 for i, label in enumerate(file.point_labels)]
    _flag(channels)
    lengths = [file.analogs.shape[1] / file.analog_rate] if file.analog_labels else []
    lengths += [file.points.shape[2] / file.point_rate] if file.point_labels else []
    return FileReport(path, "c3d", min(lengths) if lengths else None, channels)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def inspect_text(path: Path) -> FileReport:
    """Delimiter, header and columns of a delimited-text recording, found from its first rows."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error})") from None
    numeric = lambda line, d: bool(line.strip()) and all(_is_number(t) for t in split_fields(line, d) if t)  # noqa: E731
    delimiter = next((d for d in ("\t", ",", ";") if any(d in line and numeric(line, d) for line in lines[:200])), None)
    first = next((i for i, line in enumerate(lines) if numeric(line, delimiter)), None)
    if first is None:
        raise ValueError(f"{path}: no numeric rows found (is it a delimited-text recording?)")
    body = [split_fields(line, delimiter) for line in lines[first:] if line.strip()]
    width = max(set(len(r) for r in body[:1000]), key=[len(r) for r in body[:1000]].count)
    rows = np.array([[float(t) for t in r] for r in body if len(r) == width and all(_is_number(t) for t in r)])
    names_line = next((i for i in range(first - 1, -1, -1) if len(split_fields(lines[i], delimiter)) == width
                       and not numeric(lines[i], delimiter)), None)
    names = split_fields(lines[names_line], delimiter) if names_line is not None else [f"#{k}" for k in range(width)]
    described = _described(lines[:first], width) if names_line is None else None  # loggers' "Channel 1: 'RF' ... mV"
    time_col = next((k for k, n in enumerate(names) if re.fullmatch(r"(?i)t|time|time_?s|timestamp|seconds?", n)), None)
    rate = None
    if time_col is not None and len(rows) > 2:
        step = float(np.median(np.diff(rows[:, time_col])))
        rate = _round(1.0 / step) if step > 0 else None
    rate = rate or _rate_in_header(lines[:first])
    channels = []
    for k, name in enumerate(names):
        column = rows[:, k]
        changes = np.flatnonzero(np.diff(column) != 0)
        held = int(round(float(np.median(np.diff(changes))))) if len(changes) > 2 else 1
        label, unit = described[k] if described else (name, _unit_in_header(lines[:first], name))
        channel = _channel(name, "column", rate, unit, column)
        channel.note = label if described else ""
        channel.held_rows = max(held, 1)
        channels.append(channel)
    _flag([c for k, c in enumerate(channels) if k != time_col])
    duration = len(rows) / rate if rate else None
    return FileReport(path, "text", duration, channels,
                      {"delimiter": delimiter, "header_lines": first, "names_line": names_line, "rows": len(rows),
                       "time_column": names[time_col] if time_col is not None else None})


def _described(header: list[str], width: int) -> list[tuple[str, str]] | None:
    """(name, unit) per column from header lines that each quote one column's name, in order, when
    there is one such line per column."""
    quoted = [(m[1], line) for line in header if (m := re.search(r"['\"]([^'\"]+)['\"]", line))]
    if len(quoted) != width:
        return None
    return [(name, next((u for u in UNITS if re.search(rf"\b{re.escape(u)}\b", line.replace(name, ""))), ""))
            for name, line in quoted]


def _round(rate: float) -> float:
    return float(f"{rate:.6g}")


def _rate_in_header(header: list[str]) -> float | None:
    for line in header:
        match = re.search(r"(\d+(?:\.\d+)?)\s*(?:Hz|samples per second)", line, re.I)
        if match:
            return float(match[1])
    return None


def _unit_in_header(header: list[str], name: str) -> str:
    for line in header:
        if re.search(rf"['\"]?\b{re.escape(name)}\b['\"]?", line):
            for unit in UNITS:
                if re.search(rf"\b{re.escape(unit)}\b", line):
                    return unit
    return ""


def inspect(paths: list[Path]) -> list[FileReport]:
    """A report per recording file in `paths` (files and directories; C3D and delimited text)."""
    files = []
    for path in map(Path, paths):
        if path.is_dir():
            files += sorted(p for p in path.iterdir() if p.suffix.lower() in (".c3d", *TEXT_SUFFIXES))
        elif path.is_file():
            files.append(path)
        else:
            raise ValueError(f"{path}: no such file or directory")
    if not files:
        raise ValueError(f"{', '.join(map(str, paths))}: no C3D or delimited-text ({', '.join(TEXT_SUFFIXES)}) files")
    return [inspect_c3d(p) if p.suffix.lower() == ".c3d" else inspect_text(p) for p in files]


def _name(label: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_") or "channel"


def _sided(labels: list[str]) -> dict[str, str]:
    """label -> its `{side}` form, for labels that come in L/R pairs (`L Rect`/`R Rect`, `LKneeAngles`)."""
    out = {}
    for label in labels:
        if label[:1] in "LR" and ("RL"[label[:1] == "R"] + label[1:]) in labels:
            out[label] = "{side}" + label[1:]
    return out


def skeleton(reports: list[FileReport], schema_file: str) -> tuple[dict, dict]:
    """(format, schema) skeletons from the first file's report, for a user to check and complete."""
    first = reports[0]
    voltage = lambda c: UNITS.get(c.unit, ("",))[0] == "voltage"  # noqa: E731
    angle = lambda c: UNITS.get(c.unit, ("",))[0] == "angle" or "angle" in c.label.lower()  # noqa: E731
    named = lambda c: f"{c.label} {c.note}".lower()  # noqa: E731
    knee = next((c for c in first.channels if "knee" in named(c) and (angle(c) or first.family == "text")), None)
    angles = [c for c in first.channels if angle(c)]
    knee = knee or (angles[0] if len(angles) == 1 else None)  # the one angle of a file
    time_column = first.text.get("time_column")
    emg = [c for c in first.channels if c is not knee and "flat" not in c.flags and c.label != time_column and c.std > 0
           and (voltage(c) or (first.family == "text" and not c.unit))]  # a text column without a unit: a candidate
    sided = _sided([c.label for c in first.channels]) if first.family == "c3d" else {}
    chosen, channels, schema_channels = set(), {}, []
    rates = [c.rate_hz for c in first.channels if c.rate_hz]
    clock = min([c.rate_hz for c in emg if c.rate_hz] or rates or [1000.0])
    for c, group in [*((c, "emg") for c in emg), *(((knee, "gon"),) if knee else ())]:
        label = sided.get(c.label, c.label)
        if label in chosen:
            continue
        chosen.add(label)
        name = "knee_sagittal" if c is knee else _name(c.note or label.replace("{side}", ""))
        name = name if name[0].isalpha() else f"ch{name}"
        if first.family == "c3d":
            channels[name] = {c.kind: label, **({"component": "x"} if c.kind == "point" else {})}
        else:
            channels[name] = c.label
        unit = "mV" if group == "emg" else "deg"
        schema_channels.append({"name": name, "group": group, "unit": unit,
                                "rate_hz": _round(c.rate_hz / c.held_rows) if c.rate_hz else clock})
    if knee is None:
        channels["knee_sagittal"] = ({"point": "FILL IN: the knee angle's label", "component": "x"} if first.family == "c3d"
                                     else "FILL IN: the knee angle's column")
        schema_channels.append({"name": "knee_sagittal", "group": "gon", "unit": "deg", "rate_hz": clock})
    todo = ["check each channel's label, group and unit", "set knee_flexion to the sign of flexion in the file",
            "add \"subject\": a regex on the file stem with (?P<subject>...), or a file,subject CSV, "
            "unless the files of one folder are one person's"]
    fmt = {"description": "Written by `kneecast data inspect` from " + first.path.name + ". To do: " + "; ".join(todo) + ".",
           "format": first.family, "schema": schema_file, "knee_flexion": "positive", "channels": channels}
    if sided:
        fmt["sides"] = ["L", "R"]
    if first.family == "c3d":
        fmt["disconnected"] = {"rule": "relative", "ratio": 0.05}
    else:
        fmt |= {"delimiter": first.text["delimiter"], "header_lines": first.text["header_lines"]}
        if first.text["names_line"] is not None:
            fmt["names_line"] = first.text["names_line"]
        held = {name: _round(c.rate_hz / c.held_rows) for c in first.channels for name, label in channels.items()
                if label == c.label and c.held_rows > 1 and c.rate_hz}
        if first.text["time_column"] and not held:
            fmt["time_column"] = first.text["time_column"]
        else:  # a held column's true samples are every k-th row of a constant rate
            fmt["sample_rate_hz"] = first.channels[0].rate_hz or "FILL IN: the file's sample rate"
        if held:
            fmt["original_rates_hz"] = held
    schema = {"name": Path(schema_file).name.split(".")[0], "description": "Written by `kneecast data inspect`: check it.",
              "sample_rate_hz": clock, "target": {"channel": "knee_sagittal", "knee_flexion": "positive"},
              "channels": schema_channels}
    return fmt, schema

