"""The model repository refuses every kind of broken artifact with an error naming the file and problem.

Each test copies the bundled model (a real export) into a temporary repository and breaks one thing.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import jsonschema
import numpy as np
import onnxruntime as ort
import pytest

from kneecast.manifest import SCHEMA_PATH, ManifestError, load_manifest, parse_manifest, schema_text
from kneecast.service.repository import ModelArtifactError, ModelRepository
from tests.common import REPO

BUNDLED = REPO / "models" / "focalgatednet" / "1"


@pytest.fixture
def repo(tmp_path: Path) -> ModelRepository:
    shutil.copytree(BUNDLED, tmp_path / "focalgatednet" / "1")
    return ModelRepository(tmp_path)


def folder(repo: ModelRepository, version: int = 1) -> Path:
    return repo.root / "focalgatednet" / str(version)


def edit_manifest(repo: ModelRepository, change, version: int = 1) -> Path:
    path = folder(repo, version) / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))
    return path


def rehash(manifest: dict, onnx_path: Path, variant: str = "fp32") -> None:
    data = onnx_path.read_bytes()
    manifest["files"][variant].update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest())


def test_loads_and_runs_the_bundled_model(repo):
    assert repo.list() == [("focalgatednet", [1])]
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    for variant in ("fp32", "int8"):
        model = repo.load("focalgatednet", variant=variant, session_options=options)
        assert (model.name, model.version, model.variant) == ("focalgatednet", 1, variant)
        assert (model.seq_len, model.pred_len, model.n_channels, model.sample_rate_hz) == (128, 100, 40, 1000)
        assert model.horizons_ms[0] == 1.0 and model.horizons_ms[-1] == 100.0
        assert model.channel_names[0] == "gastrocmed" and model.channel_units[0] == "mV"
        assert model.session.get_session_options().intra_op_num_threads == 1
        out = model.run(np.zeros((3, 128, 40), np.float32))
        assert out.shape == (3, 100) and out.dtype == np.float32 and np.isfinite(out).all()


def test_highest_numbered_version_wins_unless_asked(repo):
    for version in (2, 10):
        shutil.copytree(folder(repo), folder(repo, version))
        edit_manifest(repo, lambda m, v=version: m.update(version=v), version)
    for other in ("latest", "²", "٣", "0"):  # not a positive ASCII number ("²".isdigit() is True): ignored, as in Triton
        (repo.root / "focalgatednet" / other).mkdir()
    assert repo.list() == [("focalgatednet", [1, 2, 10])]
    assert repo.load("focalgatednet").version == 10
    assert repo.load("focalgatednet", version=2).version == 2


def test_unknown_model_version_and_variant(repo):
    with pytest.raises(ModelArtifactError, match="unknown model 'nope'.*focalgatednet"):
        repo.load("nope")
    with pytest.raises(ModelArtifactError, match=r"no version 7; it has \[1\]"):
        repo.load("focalgatednet", version=7)
    with pytest.raises(ModelArtifactError, match=r"no variant 'fp16'; it has \['fp32', 'int8'\]"):
        repo.load("focalgatednet", variant="fp16")
    with pytest.raises(ModelArtifactError, match="does not exist"):
        ModelRepository(repo.root / "missing").list()


def test_missing_manifest(repo):
    (folder(repo) / "manifest.json").unlink()
    with pytest.raises(ModelArtifactError, match=r"1/manifest.json: missing manifest"):
        repo.load("focalgatednet")


def test_manifest_that_is_not_json(repo):
    (folder(repo) / "manifest.json").write_text('{"name": "focalgatednet",')
    with pytest.raises(ModelArtifactError, match=r"manifest.json: manifest is not valid JSON"):
        repo.load("focalgatednet")


def test_manifest_that_breaks_the_schema_names_the_field(repo):
    edit_manifest(repo, lambda m: m.pop("seq_len"))
    with pytest.raises(ModelArtifactError, match=r"manifest.json: invalid manifest at \$ \(top level\): 'seq_len' is a required"):
        repo.load("focalgatednet")
    edit_manifest(repo, lambda m: m.update(seq_len=128) or m["files"]["fp32"].update(sha256="xyz"))
    with pytest.raises(ModelArtifactError, match=r"invalid manifest at \$\.files\.fp32\.sha256: 'xyz' does not match"):
        repo.load("focalgatednet")


def test_manifest_inconsistent_with_itself(repo):
    edit_manifest(repo, lambda m: m.update(horizons_ms=m["horizons_ms"][:50]))
    with pytest.raises(ModelArtifactError, match=r"inconsistent manifest: horizons_ms must list every output step"):
        repo.load("focalgatednet")


def test_manifest_in_the_wrong_folder(repo):
    edit_manifest(repo, lambda m: m.update(version=3))
    with pytest.raises(ModelArtifactError, match=r"manifest says 'focalgatednet' version 3 but lives in focalgatednet/1"):
        repo.load("focalgatednet")


def test_missing_onnx_file(repo):
    (folder(repo) / "model.int8.onnx").unlink()
    with pytest.raises(ModelArtifactError, match=r"model.int8.onnx: missing file for variant 'int8'"):
        repo.load("focalgatednet", variant="int8")
    repo.load("focalgatednet")  # the other variant is intact


def test_truncated_onnx_file(repo):
    path = folder(repo) / "model.onnx"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelArtifactError, match=rf"model.onnx: truncated file: {len(data) // 2} bytes, the manifest says {len(data)}"):
        repo.load("focalgatednet")


def test_wrong_hash(repo):
    path = folder(repo) / "model.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one byte flipped
    path.write_bytes(bytes(data))
    with pytest.raises(ModelArtifactError, match=r"model.onnx: wrong sha256 [0-9a-f]{64}, the manifest says"):
        repo.load("focalgatednet")


def test_corrupt_graph_with_a_matching_hash(repo):
    path = folder(repo) / "model.onnx"
    path.write_bytes(b"\x08\x07 this is not a protobuf graph" * 10)
    edit_manifest(repo, lambda m: rehash(m, path))
    with pytest.raises(ModelArtifactError, match=r"model.onnx: onnxruntime cannot load the graph"):
        repo.load("focalgatednet")


def test_manifest_graph_mismatch_input_name(repo):
    edit_manifest(repo, lambda m: m["io"]["input"].update(name="x"))
    with pytest.raises(ModelArtifactError, match=r"model.onnx: manifest/graph mismatch in input: name 'window' != manifest 'x'"):
        repo.load("focalgatednet")


def test_manifest_graph_mismatch_seq_len(repo):
    def shorter(m):
        m["seq_len"], m["label_len"] = 64, 32
        m["io"]["input"]["shape"][1] = 64

    edit_manifest(repo, shorter)
    with pytest.raises(ModelArtifactError, match=r"manifest/graph mismatch in input: shape \['batch', 128, 40\] != manifest \['batch', 64, 40\]"):
        repo.load("focalgatednet")


def test_manifest_graph_mismatch_channel_count(repo):
    def drop_channel(m):
        m["channels"].pop(0)
        m["io"]["input"]["shape"][2] = 39

    edit_manifest(repo, drop_channel)
    with pytest.raises(ModelArtifactError, match=r"manifest/graph mismatch in input: shape .* != manifest \['batch', 128, 39\]"):
        repo.load("focalgatednet")


def test_manifest_graph_mismatch_pred_len(repo):
    def longer(m):
        m["pred_len"] = 120
        m["horizons_ms"] = [float(k) for k in range(1, 121)]
        m["io"]["output"]["shape"][1] = 120
        for widths in m["intervals"]["half_width_deg"].values():
            widths.extend(widths[-20:])  # a consistent manifest: only the graph disagrees

    edit_manifest(repo, longer)
    with pytest.raises(ModelArtifactError, match=r"manifest/graph mismatch in output: shape \['batch', 100\] != manifest \['batch', 120\]"):
        repo.load("focalgatednet")


def test_intervals_of_another_length_than_the_forecast_are_refused(repo):
    edit_manifest(repo, lambda m: m["intervals"]["half_width_deg"]["0.9"].pop())
    with pytest.raises(ModelArtifactError, match=r"intervals.half_width_deg\[0.9\] has 99 steps, not pred_len=100"):
        repo.load("focalgatednet")


def test_manifest_graph_mismatch_fixed_batch(repo):
    edit_manifest(repo, lambda m: m["io"]["input"]["shape"].__setitem__(0, 1))
    with pytest.raises(ModelArtifactError, match=r"manifest/graph mismatch in input: shape \['batch', 128, 40\] != manifest \[1, 128, 40\]"):
        repo.load("focalgatednet")


def test_file_path_outside_the_model_folder(repo):
    edit_manifest(repo, lambda m: m["files"]["fp32"].update(path="../../elsewhere.onnx"))
    with pytest.raises(ModelArtifactError, match=r"files.fp32.path '../../elsewhere.onnx' leaves the model folder"):
        repo.load("focalgatednet")


# --- the typed manifest ------------------------------------------------------------------------

def test_bundled_manifest_round_trips_byte_for_byte_through_the_model():
    path = BUNDLED / "manifest.json"
    manifest = load_manifest(path)
    assert manifest.to_json() == path.read_text()  # what export writes for the same values: the same bytes
    assert manifest.channels[0].rate_hz == 1000 and isinstance(manifest.channels[0].rate_hz, int)
    assert manifest.serving is None and manifest.quantization.method == "static"


def test_committed_json_schema_is_the_one_the_model_generates():
    assert SCHEMA_PATH.read_text() == schema_text(), "run `python -m kneecast.manifest` to regenerate it"
    schema = json.loads(SCHEMA_PATH.read_text())
    jsonschema.validate(json.loads((BUNDLED / "manifest.json").read_text()), schema)
    broken = json.loads((BUNDLED / "manifest.json").read_text()) | {"serving": {"max_bach": 4}}
    with pytest.raises(jsonschema.ValidationError):  # the schema and the model refuse the same typo
        jsonschema.validate(broken, schema)
    with pytest.raises(ManifestError, match=r"invalid manifest at \$\.serving\.max_bach: Extra inputs are not permitted"):
        parse_manifest(broken)


def test_serving_block_and_preprocessing_are_read_and_unknown_top_level_keys_refused(repo):
    edit_manifest(repo, lambda m: m.update(serving={"max_batch": 4, "variant": "int8"},
                                           preprocessing=[{"kind": "envelope", "channels": ["rectusfemoris"]}]))
    model = repo.load("focalgatednet")
    assert (model.serving.max_batch, model.serving.variant, model.serving.inference_workers) == (4, "int8", None)
    assert model.manifest.preprocessing == [{"kind": "envelope", "channels": ["rectusfemoris"]}]
    assert model.document()["serving"] == {"max_batch": 4, "variant": "int8"}
    assert model.channels[0] == {"name": "gastrocmed", "group": "emg", "unit": "mV", "rate_hz": 1000, "note": "band-pass 20-400 Hz"}
    edit_manifest(repo, lambda m: m.update(serving={"max_batch": 0}))
    with pytest.raises(ModelArtifactError, match=r"manifest.json: invalid manifest at \$\.serving\.max_batch: .*greater than or equal to 1"):
        repo.load("focalgatednet")
    edit_manifest(repo, lambda m: m.pop("serving") and m.update(servign={"max_batch": 4}))
    with pytest.raises(ModelArtifactError, match=r"manifest.json: invalid manifest at \$\.servign: Extra inputs are not permitted"):
        repo.load("focalgatednet")


def test_a_wrong_type_in_a_union_field_names_the_field_and_the_types(repo):
    edit_manifest(repo, lambda m: m.update(sample_rate_hz="fast"))
    with pytest.raises(ModelArtifactError, match=r"invalid manifest at \$\.sample_rate_hz: should be int or float \(got 'fast'\)"):
        repo.load("focalgatednet")
    edit_manifest(repo, lambda m: m.update(sample_rate_hz=1000.0) or m["io"]["input"]["shape"].__setitem__(0, 1.5))
    with pytest.raises(ModelArtifactError, match=r"invalid manifest at \$\.io\.input\.shape\[0\]: should be int or str \(got 1\.5\)"):
        repo.load("focalgatednet")


def test_manifest_target_must_be_an_input_channel(repo):
    edit_manifest(repo, lambda m: m["target"].update(channel="knee"))
    with pytest.raises(ModelArtifactError, match=r"inconsistent manifest: target channel 'knee' is not an input channel"):
        repo.load("focalgatednet")
