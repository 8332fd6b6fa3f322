"""The model manifest (`models/<name>/<version>/manifest.json`) as typed models, owned by neither side.

Export builds a `Manifest` and writes `document()`; the service reads one with `parse_manifest`. Both
import this module, which needs pydantic alone. The JSON Schema beside it (`manifest.schema.json`) is
generated from these models: `python -m kneecast.manifest` rewrites it, a test checks they agree.

Unknown keys: refused in every block the service acts on (top level, channels, target, io, files,
parity, quantization, intervals, serving), so a misspelt `serving` key is an error, not a silently ignored
setting; allowed in the descriptive records (`training_data`, `exporter`, `adaptation`) and in the free-form
`config`, `metrics`, `recipe` and `preprocessing`. An optional field left out and one set to null mean
the same, and `document()` writes neither.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

MANIFEST_FILE = "manifest.json"
SCHEMA_PATH = Path(__file__).with_name("manifest.schema.json")
UNION_MEMBERS = {"int", "float", "str"}  # how pydantic names a union member in an error's location
Number = int | float  # keeps 1000 as 1000 and 1000.0 as 1000.0, so a manifest round-trips byte for byte


class ManifestError(ValueError):
    """A manifest that cannot be used: the message names the file and the field or rule broken."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Record(BaseModel):
    model_config = ConfigDict(extra="allow")


class ServingPolicy(Strict):
    """Per-model serving policy (Triton's config.pbtxt idea): every field optional, a flag overrides it.

    The names are those of the service's Settings fields, so a manifest value and a flag mean the same.
    """

    variant: Literal["fp32", "int8", "bf16"] | None = None  # bf16: the fp32 file computed in bfloat16 (openvino)
    runtime: Literal["onnxruntime", "openvino"] | None = None
    max_batch: int | None = Field(None, ge=1)
    max_queue_delay_ms: float | None = Field(None, ge=0)
    inference_workers: int | None = Field(None, ge=1)
    intra_op_threads: int | None = Field(None, ge=1)
    inter_op_threads: int | None = Field(None, ge=1)
    graph_optimization: Literal["disable", "basic", "extended", "all"] | None = None


class ChannelInfo(Strict):
    """One model input channel, in the order of the input's last axis."""

    name: str
    group: str
    unit: str
    rate_hz: Number
    note: str | None = None


class Target(Strict):
    channel: str
    unit: str
    knee_flexion: Literal["positive", "negative"]


class Tensor(Strict):
    name: str
    shape: list[int | str]  # a string is a named dynamic dim ("batch")
    dtype: Literal["float32"]
    units: str | None = None


class TensorIO(Strict):
    input: Tensor
    output: Tensor


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class FileEntry(Strict):
    """One ONNX file beside the manifest, with the size and hash the service checks before loading."""

    path: str  # relative to the manifest's folder
    bytes: int = Field(ge=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")

    @classmethod
    def of(cls, path: Path, folder: Path) -> "FileEntry":
        return cls(path=path.relative_to(folder).as_posix(), bytes=path.stat().st_size, sha256=sha256_of(path))


class TrainingData(Record):
    """What the model was trained and tested on (the training data summary)."""

    source: str
    protocol: str | None = None
    subjects: list[str]
    held_out: list[str] | None  # required, null under the paper protocol: the test people
    validation_people: list[str] | None = None  # loso: people held out from training for validation and selection
    trials: int | None = None
    modes: list[str] | None = None
    frames: dict[str, int] | None = None
    windows: dict[str, int]
    train_stride: int | None = None
    eval_stride: int | None = None
    seed: int
    runs: int | None = None
    training: dict[str, Any] | None = None


class RuntimeParity(Strict):
    """One runtime and precision checked at export against the fp32 reference: fp32 must match PyTorch
    within tolerance_deg; bf16 and int8 must keep their MAE delta per horizon within their stated bound."""

    runtime: str
    version: str | None = None
    variant: Literal["fp32", "int8", "bf16"]
    reference: str
    max_abs_diff_deg: float
    tolerance_deg: float | None = None  # bound on max_abs_diff_deg (fp32)
    worst_mae_delta_deg: float | None = None
    mae_delta_bound_deg: float | None = None  # bound on the worst per-horizon MAE delta (bf16, int8)
    passed: bool


class Parity(Strict):
    """How far the fp32 graph is from PyTorch eager on real windows (and each optional runtime from it)."""

    windows: int = Field(ge=0)
    split: str | None = None
    reference: str | None = None
    max_abs_diff_deg: float
    mean_abs_diff_deg: float | None = None
    tolerance_deg: float | None = None
    runtimes: list[RuntimeParity] | None = None


class Exporter(Record):
    exporter: str
    torch: str | None = None
    onnx: str | None = None
    ir_version: int | None = None
    opset: int | None = None
    checker: str | None = None
    onnxruntime: str | None = None


class CalibratedOn(Strict):
    split: Literal["val", "wearer"]  # wearer: an adapted model's, on the first half of its wearer's held-out part
    people: list[str] | None  # the validation people (--protocol loso) or the wearer; None: the later part of each trial
    windows: int = Field(ge=1)


class IntervalScores(Strict):
    """The test windows' empirical coverage and the interval's width, per coverage and reported horizon."""

    windows: int = Field(ge=1)
    coverage: dict[str, dict[str, float]]
    width_deg: dict[str, dict[str, float]]


class Intervals(Strict):
    """Forecast intervals calibrated at export (export/intervals.py): per coverage ("0.9"), the half
    width in degrees of each output step, from the validation windows' absolute errors."""

    method: str
    calibrated_on: CalibratedOn
    half_width_deg: dict[str, list[float]]
    test: IntervalScores


class Adaptation(Record):
    """How `kneecast adapt` (training/adapt.py) made this version from a base one: the base, the wearer's
    recording and how it was split in time, and the MAE per reported horizon (ms -> deg) on the held-out
    part of the base model, the adapted one and both floors. `forced`: published although worse than
    the base at some horizon (`--force`)."""

    base: dict[str, Any]  # name, version, the base's fp32 sha256
    recording: dict[str, Any]  # files with sha256, the wearer, seconds adapted on and held out
    base_mae: dict[str, float]
    adapted_mae: dict[str, float]
    floors_mae: dict[str, dict[str, float]]
    forced: bool


class Quantization(Strict):
    """How the int8 variant was made and what it costs in accuracy against the true future."""

    method: Literal["dynamic", "static"]
    weight_type: str
    op_types: list[str]
    onnxruntime: str
    activation_type: str | None = None
    format: str | None = None
    calibration_windows: int | None = None
    per_channel: bool | None = None
    keep_fp32: dict[str, list[str]] | None = None  # quantizable nodes left fp32, by rule (export/quantize.py)
    accuracy: dict[str, Any] | None = None


class Manifest(Strict):
    """manifest.json beside each models/<name>/<version>/model.onnx: what the service needs to serve a
    model, and how it was made."""

    model_config = ConfigDict(extra="forbid", title="kneecast model manifest")

    manifest_version: Literal[1]
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]*$")
    version: int = Field(ge=1)
    architecture: str
    preset: str
    parameters: int = Field(ge=0)
    config: dict[str, Any] | None = None  # the model's config dataclass
    channel_schema: str | None = None
    channels: list[ChannelInfo] = Field(min_length=1)
    sample_rate_hz: Number = Field(gt=0)
    seq_len: int = Field(ge=1)
    label_len: int = Field(ge=0)
    pred_len: int = Field(ge=1)
    horizons_ms: list[Number] = Field(min_length=1, description="Horizon of each output step in ms (k*1000/sample_rate_hz).")
    target: Target
    io: TensorIO
    files: dict[str, FileEntry] = Field(description="Variant name (fp32, int8, ...) -> ONNX file beside the manifest.")
    training_data: TrainingData
    metrics: dict[str, Any] = Field(description="Evaluation per split and reported horizon, degrees.")
    parity: Parity
    opset: int = Field(ge=17)
    exporter: Exporter
    quantization: Quantization | None = None
    intervals: Intervals | None = None  # absent from manifests exported before intervals were calibrated
    checkpoint: FileEntry | None = None  # the PyTorch checkpoint `kneecast adapt` fine-tunes; the service never reads it
    adaptation: Adaptation | None = None  # only in a version `kneecast adapt` wrote
    recipe: dict[str, Any] | None = None  # how to rebuild this artifact (the bundled model's recipe)
    serving: ServingPolicy | None = None
    preprocessing: list[dict[str, Any]] | None = None  # transform specs, interpreted by kneecast.gait.transforms

    @field_validator("files")
    @classmethod
    def has_fp32(cls, files: dict[str, FileEntry]) -> dict[str, FileEntry]:
        if "fp32" not in files:
            raise ValueError(f"the fp32 variant is required; files has {sorted(files)}")
        return files

    @model_validator(mode="after")
    def consistent(self) -> "Manifest":
        """The cross-field rules a schema cannot state."""
        problems = []
        if self.label_len > self.seq_len:
            problems.append(f"label_len {self.label_len} exceeds seq_len {self.seq_len}")
        step_ms = 1000.0 / self.sample_rate_hz
        expected = [(k + 1) * step_ms for k in range(self.pred_len)]
        if len(self.horizons_ms) != self.pred_len or not all(
            math.isclose(h, e, rel_tol=1e-6) for h, e in zip(self.horizons_ms, expected)
        ):
            problems.append(f"horizons_ms must list every output step k*{step_ms:g} ms for k=1..pred_len={self.pred_len}")
        io_input, io_output = self.io.input.shape, self.io.output.shape
        if len(io_input) != 3 or io_input[1:] != [self.seq_len, len(self.channels)]:
            problems.append(f"io.input.shape {io_input} is not [batch, seq_len={self.seq_len}, channels={len(self.channels)}]")
        if len(io_output) != 2 or io_output[1:] != [self.pred_len]:
            problems.append(f"io.output.shape {io_output} is not [batch, pred_len={self.pred_len}]")
        names = self.channel_names
        if len(set(names)) != len(names):
            problems.append(f"duplicate channel names {sorted({n for n in names if names.count(n) > 1})}")
        if self.target.channel not in names:
            problems.append(f"target channel {self.target.channel!r} is not an input channel")
        for coverage, widths in (self.intervals.half_width_deg.items() if self.intervals else ()):
            if len(widths) != self.pred_len:
                problems.append(f"intervals.half_width_deg[{coverage}] has {len(widths)} steps, not pred_len={self.pred_len}")
        if problems:
            raise ValueError("inconsistent manifest: " + "; ".join(problems))
        return self

    @property
    def channel_names(self) -> list[str]:
        return [c.name for c in self.channels]

    def document(self) -> dict:
        """JSON-ready data, as written to manifest.json (optional fields that are None left out)."""
        return self.model_dump(mode="json", exclude_defaults=True)

    def to_json(self) -> str:
        """The file's exact text: stable key order and indentation, so a rebuilt model is byte-identical."""
        return json.dumps(self.document(), indent=1) + "\n"


def parse_manifest(data: Any, where: str | Path = MANIFEST_FILE) -> Manifest:
    """Validate manifest data; raises ManifestError naming `where` and the first broken field or rule."""
    try:
        return Manifest.model_validate(data)
    except ValidationError as error:
        raise ManifestError(f"{where}: {describe(error.errors())}") from None


def load_manifest(path: str | Path) -> Manifest:
    """Read and validate one manifest.json; ManifestError names the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise ManifestError(f"{path}: missing manifest")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ManifestError(f"{path}: manifest is not valid JSON ({error})") from None
    return parse_manifest(data, path)


def describe(errors: list[dict]) -> str:
    """The first pydantic error in the manifest's terms: a JSON path and what is wrong there."""
    error = errors[0]
    loc = list(error["loc"])
    if error["type"] == "value_error" and not loc:  # a model validator: its own message says it all
        return str(error["ctx"]["error"])
    if error["type"] == "missing":
        return f"invalid manifest at {json_path(loc[:-1])}: {loc[-1]!r} is a required property"
    if error["type"] == "string_pattern_mismatch":
        return f"invalid manifest at {json_path(loc)}: {error['input']!r} does not match {error['ctx']['pattern']!r}"
    if loc and loc[-1] in UNION_MEMBERS:  # pydantic tried each member of a union (`Number`, a shape dim)
        tried = [e["loc"][-1] for e in errors if list(e["loc"][:-1]) == loc[:-1]]
        return f"invalid manifest at {json_path(loc[:-1])}: should be {' or '.join(tried)} (got {error['input']!r})"
    return f"invalid manifest at {json_path(loc)}: {error['msg']} (got {error['input']!r})"


def json_path(loc: list) -> str:
    if not loc:
        return "$ (top level)"
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc)


def schema_document() -> dict:
    """The JSON Schema of manifest.json, generated from `Manifest`."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        **Manifest.model_json_schema(),
        "description": "manifest.json beside each models/<name>/<version>/model.onnx. Written by `kneecast export`, "
                       "checked by the service's model repository before it serves anything. Generated from "
                       "kneecast/manifest.py by `python -m kneecast.manifest`; do not edit by hand.",
    }


def schema_text() -> str:
    return json.dumps(schema_document(), indent=1) + "\n"


if __name__ == "__main__":  # python -m kneecast.manifest [--check]: (re)write or check the schema file
    if sys.argv[1:] == ["--check"]:
        if SCHEMA_PATH.read_text() != schema_text():
            sys.exit(f"{SCHEMA_PATH} is out of date with kneecast/manifest.py: run `python -m kneecast.manifest`")
    else:
        SCHEMA_PATH.write_text(schema_text())
        print(f"wrote {SCHEMA_PATH}")
