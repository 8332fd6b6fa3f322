"""Format files: how a lab's recordings map onto a channel schema, one small JSON per set of files.

Two families share one reader: delimited text (`"format": "text"`, the default; gait/generic.py) and
C3D motion-capture files (`"format": "c3d"`; gait/c3d.py). A format is named by a bundled name
(`--format biomechzoo`, a file of `gait/formats/`) or by a path. Paths inside a format (its `schema`, a
`subject` CSV) are relative to the format file. An unknown key is an error naming the known ones, so a
typo never silently falls back to a default.

Subjects. A format's `subject` says which files belong to which person, so splits keep a person's
trials together: either a regex searched in the file stem with a named group `subject` (and optionally
`mode`, e.g. `"^(?P<mode>Straight|Turn)_(?P<subject>HC\\d+)[A-Z]\\d+$"`), or a CSV file with the
columns `file,subject` (a file's stem or name). A file the regex does not match is skipped, listed
with why; a regex that matches no file at all is an error. Without `subject`, the files of one
directory are the trials of one person, named after the directory: the paper protocol then uses every
one of them, each split in time.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import MISSING, fields
from pathlib import Path

FORMAT_DIR = Path(__file__).with_name("formats")
FAMILIES = ("text", "c3d")


def bundled_formats() -> list[str]:
    return sorted(p.stem for p in FORMAT_DIR.glob("*.json"))


def read_format(name_or_path: str | Path) -> tuple[Path, dict]:
    """The format file's path and its JSON object: a bundled name or a path."""
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = FORMAT_DIR / f"{name_or_path}.json"
    if not path.is_file():
        raise ValueError(f"{name_or_path}: no such format file (bundled formats: {', '.join(bundled_formats())})")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: format is not valid JSON ({error})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a format is a JSON object, got {type(data).__name__}")
    family = data.get("format", "text")
    if family not in FAMILIES:
        raise ValueError(f"{path}: \"format\": {family!r} is not known (known: {', '.join(FAMILIES)})")
    return path, data


def construct(cls, path: Path, data: dict, overrides: dict):
    """`cls(**data)` for a format dataclass, with the file's relative paths resolved, `overrides` (the
    command line's schema or knee sign) applied, and unknown or missing keys named."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{path}: unknown format keys {unknown} (known: {sorted(known)})")
    data = dict(data)
    for key in ("schema", "subject"):
        value = data.get(key)
        if isinstance(value, str) and value.endswith((".json", ".csv")) and not Path(value).is_absolute():
            data[key] = str(path.parent / value)
    data |= overrides
    missing = sorted(f.name for f in fields(cls) if f.name not in data and f.default is MISSING and f.default_factory is MISSING)
    if missing:
        raise ValueError(f"{path}: format lacks the required keys {missing}")
    try:
        return cls(**data)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: {error}") from None


def load_format(name_or_path: str | Path, **overrides):
    """The TextFormat or C3DFormat that a format file describes."""
    path, data = read_format(name_or_path)
    if data.get("format", "text") == "c3d":
        from kneecast.gait.c3d import C3DFormat

        return construct(C3DFormat, path, data, overrides)
    from kneecast.gait.generic import TextFormat

    return construct(TextFormat, path, data, overrides)


class NoFileMatches(ValueError):
    """A subject rule that matches none of the files: the format's error, which callers name the format for."""


class SubjectRule:
    """Which person (and mode) each file is, from a format's `subject` (see the module docstring)."""

    def __init__(self, rule: str | None):
        self.rule, self.pattern, self.table = rule, None, None
        if rule is None:
            return
        if rule.endswith(".csv"):
            self.table = _subject_table(Path(rule))
            return
        try:
            self.pattern = re.compile(rule)
        except re.error as error:
            raise ValueError(f"subject regex {rule!r} does not compile: {error}") from None
        if "subject" not in self.pattern.groupindex:
            raise ValueError(f"subject regex {rule!r} has no named group (?P<subject>...)")

    def assign(self, paths: list[Path], default_mode: str) -> tuple[dict[Path, tuple[str, str]], dict[Path, str]]:
        """({file: (subject, mode)}, {file skipped: why}); NoFileMatches when the rule matches no file."""
        got, skipped = {}, {}
        for path in paths:
            if self.pattern is not None:
                match = self.pattern.search(path.stem)
                if match is None:
                    skipped[path] = f"file name does not match the format's subject regex \"{self.rule}\""
                    continue
                mode = match.groupdict().get("mode")
                got[path] = (match["subject"], mode.lower() if mode else default_mode)
            elif self.table is not None:
                subject = self.table.get(path.name, self.table.get(path.stem))
                if subject is None:
                    skipped[path] = f"not listed in the format's subject table {self.rule}"
                    continue
                got[path] = (subject, default_mode)
            else:
                got[path] = (path.resolve().parent.name or "subject", default_mode)
        if paths and not got:
            raise NoFileMatches(f"the format's subject rule \"{self.rule}\" matches none of the {len(paths)} file(s) "
                             f"(e.g. {paths[0].stem!r})")
        return got, skipped


def _subject_table(path: Path) -> dict[str, str]:
    if not path.is_file():
        raise ValueError(f"subject table {path}: no such file")
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows or not {"file", "subject"} <= set(rows[0]):
        raise ValueError(f"subject table {path}: needs the columns file,subject (has {list(rows[0]) if rows else 'none'})")
    return {row["file"].strip(): row["subject"].strip() for row in rows}
