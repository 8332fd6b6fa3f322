"""manifest.json: what the service needs to know about a model, and how it was made.

The contract is the typed `kneecast.manifest.Manifest`, which the service's repository also loads
through, so an artifact the exporter writes is one the service accepts.
"""

from __future__ import annotations

from pathlib import Path

from kneecast.export.onnx_export import BATCH_DIM, INPUT_NAME, OUTPUT_NAME
from kneecast.manifest import MANIFEST_FILE, FileEntry, Manifest, Target, Tensor, TensorIO, parse_manifest
from kneecast.training.data import preprocessing as data_preprocessing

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
    intervals: dict | None = None,
    checkpoint_file: Path | None = None,
    preprocessing: list[dict] | None = None,
    adaptation: dict | None = None,
) -> Manifest:
    """The manifest of one exported model (`checkpoint` is a training.checkpoint.Checkpoint); raises
    kneecast.manifest.ManifestError naming the file and the field when it would not load.
    `preprocessing`: the transform specs the service applies to streamed input (default: those the
    checkpoint's data configuration asks for)."""
    schema, spec = checkpoint.schema, checkpoint.spec
    target = schema.channels[schema.target_index]
    return parse_manifest(dict(
        manifest_version=1,
        name=name,
        version=version,
        architecture=checkpoint.arch,
        preset=checkpoint.preset,
        parameters=parameters,
        config=config,
        channel_schema=schema.name,
        channels=schema.to_dict()["channels"],
        sample_rate_hz=schema.sample_rate_hz,
        seq_len=spec.seq_len,
        label_len=spec.label_len,
        pred_len=spec.pred_len,
        horizons_ms=[round((k + 1) * 1000.0 / schema.sample_rate_hz, 6) for k in range(spec.pred_len)],
        target=Target(channel=target.name, unit=target.unit, knee_flexion=schema.knee_flexion),
        io=TensorIO(
            input=Tensor(name=INPUT_NAME, shape=[BATCH_DIM, spec.seq_len, schema.n_channels], dtype="float32",
                         units="raw physical units of each channel (see channels)"),
            output=Tensor(name=OUTPUT_NAME, shape=[BATCH_DIM, spec.pred_len], dtype="float32",
                          units=f"{target.unit}, knee flexion {schema.knee_flexion}"),
        ),
        files={variant: FileEntry.of(path, folder) for variant, path in files.items()},
        training_data=without_timings(checkpoint.data_summary),
        preprocessing=preprocessing or (data_preprocessing(checkpoint.data, schema) if checkpoint.data is not None else None),
        metrics=checkpoint.metrics,
        parity=parity,
        opset=exporter["opset"],
        exporter=exporter,
        quantization=quantization,
        intervals=intervals,
        recipe=recipe,
        checkpoint=FileEntry.of(checkpoint_file, folder) if checkpoint_file else None,
        adaptation=adaptation,
    ), folder / MANIFEST_FILE)


def without_timings(summary: dict) -> dict:
    """The data summary minus the training wall-clock time: it differs on every run, and the manifest
    of a rebuilt model must be byte-identical."""
    if "training" not in summary:
        return summary
    return {**summary, "training": {k: v for k, v in summary["training"].items() if k != "seconds"}}


def write_manifest(manifest: Manifest, folder: Path) -> Path:
    """Write `folder/manifest.json` (stable bytes)."""
    path = folder / MANIFEST_FILE
    path.write_text(manifest.to_json())
    return path
