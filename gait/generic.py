"""Generic delimited-text recordings: a user's own files, described by a small JSON format config.

The config maps source columns to schema channels (by header name, or `#i` for the i-th column), says
where the time comes from (a time column, or a known rate) and states the knee's sign convention:
`knee_flexion` has no default, because goniometer conventions differ between sources and a wrong guess
silently inverts the target. Incomplete rows at the end of a file (loggers often pad with them) are
dropped and counted; an incomplete row anywhere else is an error.

Causal by construction: every column reaches the schema's clock by sample-and-hold (the newest row at
or before each frame; `gait.alignment.sample_and_hold`). A channel the logger stored up-sampled (UCI's
knee: 50 Hz "extrapolated" to 1 kHz, each row between two true samples pulled toward the next one) is
named in `original_rates_hz`: only its true samples, rows 0, k, 2k, ... with k = file rate / true rate,
are read, then held, so no frame depends on a later sample.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kneecast.gait.alignment import sample_and_hold
from kneecast.gait.camargo import check_stream
from kneecast.gait.format import load_format
from kneecast.gait.recording import Trial
from kneecast.gait.schema import ChannelSchema

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TextFormat:
    schema: str  # schema name (bundled) or path to its JSON
    channels: dict[str, str]  # schema channel -> source column: a header name or "#<0-based index>"
    knee_flexion: str  # "positive" | "negative": the sign of knee flexion IN THE FILE
    delimiter: str | None = None  # None: any run of whitespace
    header_lines: int = 0  # lines before the first data row
    names_line: int | None = None  # 0-based line (inside the header) holding column names
    time_column: str | None = None  # a column of times, or...
    sample_rate_hz: float | None = None  # ...a known constant rate
    time_scale_s: float = 1.0  # seconds per unit of the time column (0.001 for ms)
    original_rates_hz: dict[str, float] = field(default_factory=dict)  # channel -> its true rate, if stored up-sampled
    subject: str | None = None  # which person each file is: a regex with (?P<subject>...) or a file,subject CSV
    format: str = "text"
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.knee_flexion not in ("positive", "negative"):
            raise ValueError(f"knee_flexion must be 'positive' or 'negative', got {self.knee_flexion!r}")
        if (self.time_column is None) == (self.sample_rate_hz is None):
            raise ValueError("give exactly one of time_column or sample_rate_hz")
        if self.original_rates_hz and self.sample_rate_hz is None:
            raise ValueError("original_rates_hz needs the file's sample_rate_hz (its true samples are every k-th row)")
        for name, rate in self.original_rates_hz.items():
            step = self.sample_rate_hz / rate if rate > 0 else 0
            if rate <= 0 or abs(step - round(step)) > 1e-9 or round(step) < 1:
                raise ValueError(f"original_rates_hz[{name!r}] = {rate}: must divide the file's rate {self.sample_rate_hz} Hz")

    @classmethod
    def load(cls, name_or_path: str | Path, **overrides) -> "TextFormat":
        """A bundled format by name (`uci_lowerlimb`) or a user's JSON file by path, with `overrides`
        (e.g. the command line's schema or knee_flexion) replacing its keys (gait/format.py)."""
        fmt = load_format(name_or_path, **overrides)
        if not isinstance(fmt, cls):
            raise ValueError(f"{name_or_path}: a {fmt.format} format, not one for delimited text")
        return fmt


TEXT_SUFFIXES = (".txt", ".csv", ".tsv", ".dat")  # what a folder of delimited-text recordings holds


def split_fields(line: str, delimiter: str | None) -> list[str]:
    return [f.strip() for f in (line.split(delimiter) if delimiter else line.split())]


def load_text(path: str | Path, fmt: TextFormat | str | Path, subject: str | None = None,
              mode: str = "generic") -> Trial:
    """One delimited-text recording as a Trial on its schema's clock (knee flexion positive); `subject`
    defaults to the file's stem (a set of files gets its subjects from `gait.format.SubjectRule`)."""
    path = Path(path)
    fmt = fmt if isinstance(fmt, TextFormat) else TextFormat.load(fmt)
    schema = ChannelSchema.load(fmt.schema)
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.read().splitlines()
    if len(lines) <= fmt.header_lines:
        raise ValueError(f"{path}: no data after {fmt.header_lines} header lines")
    names = split_fields(lines[fmt.names_line], fmt.delimiter) if fmt.names_line is not None else None
    body = lines[fmt.header_lines:]
    width = len(names) if names else len(split_fields(body[0], fmt.delimiter))
    complete = [len(r) == width and all(r) for r in (split_fields(line, fmt.delimiter) for line in body)]
    last = max((i for i, ok in enumerate(complete) if ok), default=-1)
    if last < 0:
        raise ValueError(f"{path}: no complete data row of {width} columns")
    broken = [i for i in range(last) if not complete[i]]
    if broken:
        line = fmt.header_lines + broken[0] + 1
        raise ValueError(f"{path}: line {line} has not {width} values ({len(broken)} such rows before the end): "
                         f"{body[broken[0]]!r}")
    dropped = len(body) - last - 1
    if dropped:
        log.warning("%s: dropped %d incomplete trailing rows (from line %d)", path, dropped, fmt.header_lines + last + 2)
    try:
        table = np.loadtxt(body[: last + 1], delimiter=fmt.delimiter, dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise ValueError(f"{path}: non-numeric data ({error})") from error

    def column(source: str) -> int:
        if source.startswith("#"):
            index = int(source[1:])
            if not 0 <= index < width:
                raise ValueError(f"{path}: column {source} out of range (file has {width} columns)")
            return index
        lowered = [n.lower() for n in names or []]
        if source.lower() not in lowered:
            raise ValueError(f"{path}: missing column {source!r} (has {names})")
        return lowered.index(source.lower())

    missing = [c for c in schema.names if c not in fmt.channels]
    if missing:
        raise ValueError(f"format for {path}: schema {schema.name!r} channels {missing} are not mapped to columns")
    unknown = sorted(set(fmt.original_rates_hz) - set(schema.names))
    if unknown:
        raise ValueError(f"format for {path}: original_rates_hz names {unknown}, not channels of schema {schema.name!r}")
    values = table[:, [column(fmt.channels[c]) for c in schema.names]]
    if fmt.time_column is not None:
        t = table[:, column(fmt.time_column)] * fmt.time_scale_s
    else:
        t = np.arange(len(table)) / fmt.sample_rate_hz
    check_stream(t, values, schema.names, str(path), time_name=repr(fmt.time_column or "time"))
    if fmt.sample_rate_hz != schema.sample_rate_hz or fmt.original_rates_hz:  # onto the schema clock, causally
        clock = t[0] + np.arange(int((t[-1] - t[0]) * schema.sample_rate_hz + 1e-6) + 1) / schema.sample_rate_hz
        columns = []
        for k, name in enumerate(schema.names):
            step = round(fmt.sample_rate_hz / fmt.original_rates_hz[name]) if name in fmt.original_rates_hz else 1
            columns.append(sample_and_hold(clock, t[::step], values[::step, k]))
        values = np.stack(columns, 1)
    data = values.astype(np.float32)
    if fmt.knee_flexion != schema.knee_flexion:
        data[:, schema.target_index] *= -1.0
    return Trial(data, schema, subject or path.stem, mode, path.stem, schema.sample_rate_hz,
                 notes={"source": str(path), "dropped_rows": dropped})


def load_uci_lowerlimb(path: str | Path, subject: str | None = None) -> Trial:
    """A file of the UCI 'EMG dataset in Lower Limb' (e.g. 1Nmar.txt): RF, BF, VM, ST EMG + knee."""
    return load_text(path, "uci_lowerlimb", subject=subject, mode="uci")
