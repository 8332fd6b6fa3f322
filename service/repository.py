"""The model repository: `models/<name>/<version>/` with a manifest.json and ONNX files beside it.

Triton-style layout: one folder per model, numbered version folders inside it, the highest version
served unless a caller asks for another. Nothing is served on trust: `load` validates the manifest
against `service/manifest.schema.json`, checks each file's size and sha256, and opens the graph with
onnxruntime to compare its input/output names, dtypes and shapes with the manifest. Every refusal is a
`ModelArtifactError` naming the file and the problem. onnxruntime, jsonschema and numpy only: no torch.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import jsonschema
import numpy as np
import onnxruntime as ort

from kneecast.manifest import ServingPolicy

SCHEMA_PATH = Path(__file__).with_name("manifest.schema.json")
DEFAULT_ROOT = Path(__file__).resolve().parent.parent / "models"
MANIFEST = "manifest.json"
# onnxruntime's name for each manifest dtype.
ORT_DTYPES = {"float32": "tensor(float)"}


class ModelArtifactError(Exception):
    """A model that cannot be served: the message names the file (or model) and what is wrong."""


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_manifest_schema() -> dict:
    with open(SCHEMA_PATH) as f:
        return json.load(f)


def validate_manifest(manifest: dict, where: str | Path = MANIFEST) -> None:
    """Schema validation plus the cross-field rules a schema cannot state; raises ModelArtifactError."""
    validator = jsonschema.Draft202012Validator(load_manifest_schema())
    error = jsonschema.exceptions.best_match(validator.iter_errors(manifest))
    if error is not None:
        at = error.json_path if error.path else "$ (top level)"
        raise ModelArtifactError(f"{where}: invalid manifest at {at}: {error.message}")
    seq_len, pred_len, n_channels = manifest["seq_len"], manifest["pred_len"], len(manifest["channels"])
    problems = []
    if manifest["label_len"] > seq_len:
        problems.append(f"label_len {manifest['label_len']} exceeds seq_len {seq_len}")
    horizons = manifest["horizons_ms"]
    step_ms = 1000.0 / manifest["sample_rate_hz"]
    expected = [(k + 1) * step_ms for k in range(pred_len)]
    if len(horizons) != pred_len or not all(math.isclose(h, e, rel_tol=1e-6) for h, e in zip(horizons, expected)):
        problems.append(f"horizons_ms must list every output step k*{step_ms:g} ms for k=1..pred_len={pred_len}")
    io_input, io_output = manifest["io"]["input"]["shape"], manifest["io"]["output"]["shape"]
    if len(io_input) != 3 or io_input[1:] != [seq_len, n_channels]:
        problems.append(f"io.input.shape {io_input} is not [batch, seq_len={seq_len}, channels={n_channels}]")
    if len(io_output) != 2 or io_output[1:] != [pred_len]:
        problems.append(f"io.output.shape {io_output} is not [batch, pred_len={pred_len}]")
    names = [c["name"] for c in manifest["channels"]]
    if len(set(names)) != len(names):
        problems.append(f"duplicate channel names {sorted({n for n in names if names.count(n) > 1})}")
    if manifest["target"]["channel"] not in names:
        problems.append(f"target channel {manifest['target']['channel']!r} is not an input channel")
    if problems:
        raise ModelArtifactError(f"{where}: inconsistent manifest: " + "; ".join(problems))


@dataclass
class LoadedModel:
    """A verified model ready to run: its manifest, the chosen variant and its onnxruntime session."""

    manifest: dict
    variant: str
    path: Path  # the ONNX file
    session: ort.InferenceSession
    input_name: str
    output_name: str

    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def version(self) -> int:
        return self.manifest["version"]

    @property
    def channels(self) -> list[dict]:
        return self.manifest["channels"]

    @property
    def channel_names(self) -> list[str]:
        return [c["name"] for c in self.channels]

    @property
    def channel_units(self) -> list[str]:
        return [c["unit"] for c in self.channels]

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def seq_len(self) -> int:
        return self.manifest["seq_len"]

    @property
    def label_len(self) -> int:
        return self.manifest["label_len"]

    @property
    def pred_len(self) -> int:
        return self.manifest["pred_len"]

    @property
    def sample_rate_hz(self) -> float:
        return self.manifest["sample_rate_hz"]

    @property
    def horizons_ms(self) -> list[float]:
        return self.manifest["horizons_ms"]

    @property
    def serving(self) -> ServingPolicy:
        """The manifest's serving policy (all fields None when it has no `serving` block)."""
        return ServingPolicy.model_validate(self.manifest.get("serving") or {})

    def document(self) -> dict:
        """The manifest as JSON-ready data (what `GET /v1/models` shows)."""
        return self.manifest

    def run(self, windows: np.ndarray) -> np.ndarray:
        """Raw windows float32 [B, seq_len, channels] -> knee angle in degrees [B, pred_len]."""
        return self.session.run([self.output_name], {self.input_name: windows})[0]


class ModelRepository:
    """`root/<name>/<version>/`: lists models and loads verified ones."""

    def __init__(self, root: str | Path = DEFAULT_ROOT):
        self.root = Path(root)

    def names(self) -> list[str]:
        if not self.root.is_dir():
            raise ModelArtifactError(f"{self.root}: model repository folder does not exist")
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))

    def versions(self, name: str) -> list[int]:
        """Numbered version folders of `name`, ascending (other folders are ignored, as in Triton)."""
        folder = self.root / name
        if name not in self.names():
            raise ModelArtifactError(f"{folder}: unknown model {name!r}; the repository has {self.names() or 'none'}")
        return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit() and int(p.name) > 0)

    def list(self) -> list[tuple[str, list[int]]]:
        return [(name, self.versions(name)) for name in self.names()]

    def resolve(self, name: str, version: int | None = None) -> Path:
        """The folder of `name` at `version` (the highest when None)."""
        versions = self.versions(name)
        if not versions:
            raise ModelArtifactError(f"{self.root / name}: model {name!r} has no numbered version folders")
        if version is None:
            version = versions[-1]
        if version not in versions:
            raise ModelArtifactError(f"{self.root / name}: model {name!r} has no version {version}; it has {versions}")
        return self.root / name / str(version)

    def manifest(self, name: str, version: int | None = None) -> dict:
        """The validated manifest of `name` at `version` (highest when None)."""
        folder = self.resolve(name, version)
        path = folder / MANIFEST
        if not path.is_file():
            raise ModelArtifactError(f"{path}: missing manifest")
        try:
            manifest = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ModelArtifactError(f"{path}: manifest is not valid JSON ({error})") from None
        validate_manifest(manifest, path)
        if manifest["name"] != name or manifest["version"] != int(folder.name):
            raise ModelArtifactError(
                f"{path}: manifest says {manifest['name']!r} version {manifest['version']} "
                f"but lives in {name}/{folder.name}"
            )
        return manifest

    def verify_file(self, folder: Path, variant: str, entry: dict) -> Path:
        """The variant's file, after checking it exists, has the manifest's size and sha256."""
        path = (folder / entry["path"]).resolve()
        if folder.resolve() not in path.parents:
            raise ModelArtifactError(f"{folder / MANIFEST}: files.{variant}.path {entry['path']!r} leaves the model folder")
        if not path.is_file():
            raise ModelArtifactError(f"{path}: missing file for variant {variant!r}")
        size = path.stat().st_size
        if size != entry["bytes"]:
            kind = "truncated" if size < entry["bytes"] else "oversized"
            raise ModelArtifactError(f"{path}: {kind} file: {size} bytes, the manifest says {entry['bytes']}")
        digest = sha256_of(path)
        if digest != entry["sha256"]:
            raise ModelArtifactError(f"{path}: wrong sha256 {digest}, the manifest says {entry['sha256']}")
        return path

    def load(
        self,
        name: str,
        version: int | None = None,
        variant: str = "fp32",
        session_options: ort.SessionOptions | None = None,
        providers: list[str] | None = None,
    ) -> LoadedModel:
        """Verify and open one variant of a model. `session_options` is the caller's (threads etc.)."""
        manifest = self.manifest(name, version)
        folder = self.resolve(name, manifest["version"])
        if variant not in manifest["files"]:
            raise ModelArtifactError(
                f"{folder / MANIFEST}: model {name!r} version {manifest['version']} has no variant {variant!r}; "
                f"it has {sorted(manifest['files'])}"
            )
        path = self.verify_file(folder, variant, manifest["files"][variant])
        try:
            session = ort.InferenceSession(
                str(path), sess_options=session_options, providers=providers or ["CPUExecutionProvider"]
            )
        except Exception as error:  # onnxruntime raises several unrelated types for a bad graph
            raise ModelArtifactError(f"{path}: onnxruntime cannot load the graph: {error}") from None
        check_graph(session, manifest, path)
        return LoadedModel(manifest, variant, path, session, manifest["io"]["input"]["name"], manifest["io"]["output"]["name"])


def check_graph(session: ort.InferenceSession, manifest: dict, path: Path) -> None:
    """The graph's single input and output must be the manifest's: name, dtype and shape."""
    for role, nodes in (("input", session.get_inputs()), ("output", session.get_outputs())):
        want = manifest["io"][role]
        if len(nodes) != 1:
            raise ModelArtifactError(
                f"{path}: manifest/graph mismatch: the graph has {len(nodes)} {role}s {[n.name for n in nodes]}, expected 1"
            )
        node = nodes[0]
        problems = []
        if node.name != want["name"]:
            problems.append(f"name {node.name!r} != manifest {want['name']!r}")
        if node.type != ORT_DTYPES[want["dtype"]]:
            problems.append(f"dtype {node.type} != manifest {want['dtype']}")
        if not shapes_match(node.shape, want["shape"]):
            problems.append(f"shape {node.shape} != manifest {want['shape']}")
        if problems:
            raise ModelArtifactError(f"{path}: manifest/graph mismatch in {role}: " + "; ".join(problems))


def shapes_match(graph: list, manifest: list) -> bool:
    """Integer dims must be equal; a named (string) manifest dim must be dynamic in the graph."""
    if len(graph) != len(manifest):
        return False
    for got, want in zip(graph, manifest):
        if isinstance(want, int):
            if got != want:
                return False
        elif isinstance(got, int):  # manifest says dynamic, graph fixes it
            return False
    return True
