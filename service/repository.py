"""The model repository: `models/<name>/<version>/` with a manifest.json and ONNX files beside it.

Triton-style layout: one folder per model, numbered version folders inside it, the highest version
served unless a caller asks for another. Nothing is served on trust: `load` validates the manifest
through the typed model in `kneecast.manifest`, checks each file's size and sha256, and opens the graph
with onnxruntime to compare its input/output names, dtypes and shapes with the manifest. Every refusal
is a `ModelArtifactError` naming the file and the problem. onnxruntime, pydantic and numpy only: no torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import onnxruntime as ort

from kneecast.manifest import (
    MANIFEST_FILE, FileEntry, Manifest, ManifestError, ServingPolicy, Tensor, load_manifest, sha256_of,
)

if TYPE_CHECKING:
    from .backends import Backend
    from .runtime_choice import RuntimeChoice

DEFAULT_ROOT = Path(__file__).resolve().parent.parent / "models"
# onnxruntime's name for each manifest dtype.
ORT_DTYPES = {"float32": "tensor(float)"}


class ModelArtifactError(Exception):
    """A model that cannot be served: the message names the file (or model) and what is wrong."""


@dataclass
class LoadedModel:
    """A verified model ready to run: its manifest, the variant, its onnxruntime session (which checked
    the graph against the manifest) and, once the service opened it (engine.load_model), the backend
    that serves it on its runtime (service.backends)."""

    manifest: Manifest
    variant: str
    path: Path  # the ONNX file
    session: ort.InferenceSession
    input_name: str
    output_name: str
    backend: Backend | None = None  # None: run on the verifying session
    runtime: str = "onnxruntime"
    choice: RuntimeChoice | None = None  # how the service chose runtime and variant (service.runtime_choice)

    @property
    def name(self) -> str:
        return self.manifest.name

    @property
    def version(self) -> int:
        return self.manifest.version

    @property
    def channels(self) -> list[dict]:
        """The input channels as JSON-ready dicts (name, group, unit, rate_hz[, note]), in input order."""
        return [c.model_dump(mode="json", exclude_defaults=True) for c in self.manifest.channels]

    @property
    def channel_names(self) -> list[str]:
        return self.manifest.channel_names

    @property
    def channel_units(self) -> list[str]:
        return [c.unit for c in self.manifest.channels]

    @property
    def n_channels(self) -> int:
        return len(self.manifest.channels)

    @property
    def seq_len(self) -> int:
        return self.manifest.seq_len

    @property
    def label_len(self) -> int:
        return self.manifest.label_len

    @property
    def pred_len(self) -> int:
        return self.manifest.pred_len

    @property
    def sample_rate_hz(self) -> float:
        return self.manifest.sample_rate_hz

    @property
    def horizons_ms(self) -> list[float]:
        return self.manifest.horizons_ms

    @property
    def serving(self) -> ServingPolicy:
        """The manifest's serving policy (all fields None when it has no `serving` block)."""
        return self.manifest.serving or ServingPolicy()

    def document(self) -> dict:
        """The manifest as JSON-ready data (what `GET /v1/models` shows)."""
        return self.manifest.document()

    def run(self, windows: np.ndarray) -> np.ndarray:
        """Raw windows float32 [B, seq_len, channels] -> knee angle in degrees [B, pred_len]."""
        if self.backend is not None:
            return self.backend.run(windows)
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
        numbered = (p.name for p in folder.iterdir() if p.is_dir() and p.name.isascii() and p.name.isdigit())  # not "²", "٣"
        return sorted(version for version in map(int, numbered) if version > 0)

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

    def manifest(self, name: str, version: int | None = None) -> Manifest:
        """The validated manifest of `name` at `version` (highest when None)."""
        folder = self.resolve(name, version)
        path = folder / MANIFEST_FILE
        try:
            manifest = load_manifest(path)
        except ManifestError as error:
            raise ModelArtifactError(str(error)) from None
        if manifest.name != name or manifest.version != int(folder.name):
            raise ModelArtifactError(
                f"{path}: manifest says {manifest.name!r} version {manifest.version} but lives in {name}/{folder.name}"
            )
        return manifest

    def verify_file(self, folder: Path, variant: str, entry: FileEntry) -> Path:
        """The variant's file, after checking it exists, has the manifest's size and sha256."""
        path = (folder / entry.path).resolve()
        if folder.resolve() not in path.parents:
            raise ModelArtifactError(f"{folder / MANIFEST_FILE}: files.{variant}.path {entry.path!r} leaves the model folder")
        if not path.is_file():
            raise ModelArtifactError(f"{path}: missing file for variant {variant!r}")
        size = path.stat().st_size
        if size != entry.bytes:
            kind = "truncated" if size < entry.bytes else "oversized"
            raise ModelArtifactError(f"{path}: {kind} file: {size} bytes, the manifest says {entry.bytes}")
        digest = sha256_of(path)
        if digest != entry.sha256:
            raise ModelArtifactError(f"{path}: wrong sha256 {digest}, the manifest says {entry.sha256}")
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
        return self.open(self.manifest(name, version), variant, session_options, providers)

    def open(
        self,
        manifest: Manifest,
        variant: str = "fp32",
        session_options: ort.SessionOptions | None = None,
        providers: list[str] | None = None,
    ) -> LoadedModel:
        """Verify and open one variant of the model whose validated manifest (`manifest()`) is given."""
        name = manifest.name
        folder = self.resolve(name, manifest.version)
        if variant not in manifest.files:
            raise ModelArtifactError(
                f"{folder / MANIFEST_FILE}: model {name!r} version {manifest.version} has no variant {variant!r}; "
                f"it has {sorted(manifest.files)}"
            )
        path = self.verify_file(folder, variant, manifest.files[variant])
        try:
            session = ort.InferenceSession(
                str(path), sess_options=session_options, providers=providers or ["CPUExecutionProvider"]
            )
        except Exception as error:  # onnxruntime raises several unrelated types for a bad graph
            raise ModelArtifactError(f"{path}: onnxruntime cannot load the graph: {error}") from None
        check_graph(session, manifest, path)
        return LoadedModel(manifest, variant, path, session, manifest.io.input.name, manifest.io.output.name)


def check_graph(session: ort.InferenceSession, manifest: Manifest, path: Path) -> None:
    """The graph's single input and output must be the manifest's: name, dtype and shape."""
    for role, nodes in (("input", session.get_inputs()), ("output", session.get_outputs())):
        want: Tensor = getattr(manifest.io, role)
        if len(nodes) != 1:
            raise ModelArtifactError(
                f"{path}: manifest/graph mismatch: the graph has {len(nodes)} {role}s {[n.name for n in nodes]}, expected 1"
            )
        node = nodes[0]
        problems = []
        if node.name != want.name:
            problems.append(f"name {node.name!r} != manifest {want.name!r}")
        if node.type != ORT_DTYPES[want.dtype]:
            problems.append(f"dtype {node.type} != manifest {want.dtype}")
        if not shapes_match(node.shape, want.shape):
            problems.append(f"shape {node.shape} != manifest {want.shape}")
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
