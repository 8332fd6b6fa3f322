"""manifest.json: what the service needs to know about a model, and how it was made.

The contract is `service/manifest.schema.json`; `write_manifest` validates against it with the same
function the service's repository uses, so an artifact the exporter writes is one the service accepts.
"""

from __future__ import annotations

import json
from pathlib import Path

from kneecast.export.onnx_export import BATCH_DIM, INPUT_NAME, OUTPUT_NAME
from kneecast.service.repository import MANIFEST, sha256_of, validate_manifest

# Horizons (ms) at which quality figures are reported: the paper's tables.
REPORT_HORIZONS_MS = [1, 20, 40, 60, 80, 100]


def file_entry(path: Path, folder: Path) -> dict:
    return {"path": path.relative_to(folder).as_posix(), "bytes": path.stat().st_size, "sha256": sha256_of(path)}


def build_manifest(
    *,
    name: str,
    version: int,
    checkpoint,
    parameters: int,
    config: dict,
    files: dict[str, Path],
    folder: Path,
    parity: dict,
    exporter: dict,
    quantization: dict | None,
    recipe: dict | None = None,
) -> dict:
    """Assemble the manifest of one exported model (`checkpoint` is a training.checkpoint.Checkpoint)."""
    schema, spec = checkpoint.schema, checkpoint.spec
    target = schema.channels[schema.target_index]
    manifest = {
        "manifest_version": 1,
        "name": name,
        "version": version,
        "architecture": checkpoint.arch,
        "preset": checkpoint.preset,
        "parameters": parameters,
        "config": config,
        "channel_schema": schema.name,
        "channels": schema.to_dict()["channels"],
        "sample_rate_hz": schema.sample_rate_hz,
        "seq_len": spec.seq_len,
        "label_len": spec.label_len,
        "pred_len": spec.pred_len,
        "horizons_ms": [round((k + 1) * 1000.0 / schema.sample_rate_hz, 6) for k in range(spec.pred_len)],
        "target": {"channel": target.name, "unit": target.unit, "knee_flexion": schema.knee_flexion},
        "io": {
            "input": {"name": INPUT_NAME, "shape": [BATCH_DIM, spec.seq_len, schema.n_channels], "dtype": "float32",
                      "units": "raw physical units of each channel (see channels)"},
            "output": {"name": OUTPUT_NAME, "shape": [BATCH_DIM, spec.pred_len], "dtype": "float32",
                       "units": f"{target.unit}, knee flexion {schema.knee_flexion}"},
        },
        "files": {variant: file_entry(path, folder) for variant, path in files.items()},
        "training_data": without_timings(checkpoint.data_summary),
        "metrics": checkpoint.metrics,
        "parity": parity,
        "opset": exporter["opset"],
        "exporter": exporter,
    }
    if quantization is not None:
        manifest["quantization"] = quantization
    if recipe is not None:
        manifest["recipe"] = recipe
    return manifest


def without_timings(summary: dict) -> dict:
    """The data summary minus the training wall-clock time: it differs on every run, and the manifest
    of a rebuilt model must be byte-identical."""
    if "training" not in summary:
        return summary
    return {**summary, "training": {k: v for k, v in summary["training"].items() if k != "seconds"}}


def write_manifest(manifest: dict, folder: Path) -> Path:
    """Validate against the service's schema, then write `folder/manifest.json` (stable bytes)."""
    path = folder / MANIFEST
    validate_manifest(manifest, path)
    path.write_text(json.dumps(manifest, indent=1) + "\n")
    return path
