"""Export a freshly trained tiny model and check what the service will rely on.

The graph passes onnx.checker, matches PyTorch eager on real evaluation windows, its manifest validates
against the service's JSON Schema, the int8 variant's accuracy cost is recorded (and re-measurable),
export is byte-for-byte repeatable, onnxruntime alone (torch blocked) loads and runs it, and every
architecture of the zoo exports.
"""

from __future__ import annotations

import json
from dataclasses import replace
import subprocess
import sys

import jsonschema
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from kneecast.export.artifact import ExportError, export_checkpoint, windows_from_dataset
from kneecast.export.onnx_export import eager_forecast
from kneecast.gait.synth import generate_trials
from kneecast.gait.windows import WindowSpec
from kneecast.manifest import SCHEMA_PATH
from kneecast.service.repository import ModelRepository
from kneecast.training.checkpoint import Checkpoint
from kneecast.training.data import DataConfig, build_dataset
from kneecast.training.train import TrainConfig, train_model
from kneecast.training.zoo import ARCHITECTURES, build
from tests.common import REPO

SPEC = WindowSpec(seq_len=32, label_len=16, pred_len=20)  # 20 ms ahead at 1 kHz: tiny but every code path
DATA = DataConfig(train_stride=5, eval_stride=2)
TINY = dict(d_model=16, n_heads=2, e_layers=1, d_layers=1, d_ff=32)


@pytest.fixture(scope="module")
def trials():
    return generate_trials(subjects=1, minutes=0.25, seed=0)


@pytest.fixture(scope="module")
def dataset(trials):
    return build_dataset(trials, SPEC, DATA, source="synthetic")


@pytest.fixture(scope="module")
def windows(dataset):
    return windows_from_dataset(dataset, max_eval=512, max_calibration=64)


@pytest.fixture(scope="module")
def checkpoint(trials):
    config = TrainConfig(epochs=1, max_train_windows=256, max_val_windows=128, progress=False, overrides=TINY)
    return train_model("focalgatednet", trials, SPEC, "compact", config, DATA, source="synthetic", eval_limit=256)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, checkpoint, windows):
    out = tmp_path_factory.mktemp("repo") / "tiny" / "1"
    manifest = export_checkpoint(checkpoint, out, windows, name="tiny")
    return out, manifest


def test_graph_passes_the_checker_with_a_dynamic_batch(exported):
    out, manifest = exported
    for variant in ("fp32", "int8"):
        graph = onnx.load(str(out / manifest["files"][variant]["path"]))
        onnx.checker.check_model(graph, full_check=True)
        dims = [d.dim_param or d.dim_value for d in graph.graph.input[0].type.tensor_type.shape.dim]
        assert dims == ["batch", SPEC.seq_len, 40]
    assert manifest["opset"] >= 17 and manifest["exporter"]["checker"] == "passed"


def test_parity_with_pytorch_on_evaluation_windows(exported, checkpoint, windows):
    out, manifest = exported
    assert manifest["parity"]["windows"] >= 256 and manifest["parity"]["split"] == "test"
    assert manifest["parity"]["max_abs_diff_deg"] <= 1e-3
    # Re-measure independently, at batch sizes the export did not use.
    session = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
    model = checkpoint.build_model()
    for batch in (1, 7):
        x = windows.eval_windows[:batch]
        got = session.run(None, {"window": x})[0]
        want = eager_forecast(model, checkpoint.normalizer, checkpoint.schema.target_index, x)
        assert got.shape == (batch, SPEC.pred_len)
        assert np.abs(got - want).max() <= 1e-3
    # Raw units in, degrees out: the forecast is on the knee's scale, not the normalised one.
    assert abs(float(got.mean()) - float(windows.eval_future_deg.mean())) < 3 * float(windows.eval_future_deg.std())


def test_manifest_validates_against_the_service_schema(exported, checkpoint):
    out, manifest = exported
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == manifest
    jsonschema.validate(on_disk, json.loads(SCHEMA_PATH.read_text()))
    assert on_disk["channels"] == checkpoint.schema.to_dict()["channels"]
    assert on_disk["horizons_ms"] == [float(k) for k in range(1, SPEC.pred_len + 1)]
    assert (on_disk["seq_len"], on_disk["label_len"], on_disk["pred_len"]) == (32, 16, 20)
    assert on_disk["target"] == {"channel": "knee_sagittal", "unit": "deg", "knee_flexion": "positive"}
    assert on_disk["parameters"] == sum(p.numel() for p in checkpoint.build_model().parameters())
    assert on_disk["training_data"]["seed"] == 0 and on_disk["metrics"]["test"]
    for entry in on_disk["files"].values():
        assert (out / entry["path"]).stat().st_size == entry["bytes"]


def test_int8_accuracy_delta_is_recorded_and_reproducible(exported, windows):
    out, manifest = exported
    accuracy = manifest["quantization"]["accuracy"]
    assert set(accuracy["per_horizon_ms"]) == {"1", "20"}  # the paper's horizons within pred_len 20
    fp32, int8 = (ort.InferenceSession(str(out / f), providers=["CPUExecutionProvider"]) for f in ("model.onnx", "model.int8.onnx"))
    x, truth = windows.eval_windows, windows.eval_future_deg.astype(np.float64)
    mae = {name: np.abs(s.run(None, {"window": x})[0] - truth).mean(axis=0) for name, s in (("fp32", fp32), ("int8", int8))}
    for h, row in accuracy["per_horizon_ms"].items():
        k = int(h) - 1
        assert row["mae_fp32_deg"] == pytest.approx(mae["fp32"][k], abs=1e-5)
        assert row["mae_int8_deg"] == pytest.approx(mae["int8"][k], abs=1e-5)
        assert row["mae_delta_deg"] == pytest.approx(mae["int8"][k] - mae["fp32"][k], abs=2e-5)
    assert (out / "model.int8.onnx").stat().st_size < (out / "model.onnx").stat().st_size


def test_intervals_are_calibrated_on_validation_windows_and_reproducible(exported, windows):
    """The manifest's half widths are the conformal quantiles of the fp32 graph's errors on the
    validation windows (never the test split), and its test coverage is recomputable from the files."""
    out, manifest = exported
    intervals = manifest["intervals"]
    assert intervals["calibrated_on"] == {"split": "val", "people": None, "windows": len(windows.val_windows)}
    fp32 = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
    val_error = np.abs(fp32.run(None, {"window": windows.val_windows})[0] - windows.val_future_deg.astype(np.float64))
    n = len(val_error)
    for c, half in intervals["half_width_deg"].items():
        assert len(half) == SPEC.pred_len
        k = int(np.ceil((n + 1) * float(c)))
        np.testing.assert_allclose(half, np.sort(val_error, axis=0)[k - 1], atol=1e-5)
    test_error = np.abs(fp32.run(None, {"window": windows.eval_windows})[0] - windows.eval_future_deg.astype(np.float64))
    for c, by_horizon in intervals["test"]["coverage"].items():
        assert set(by_horizon) == {"1", "20"}
        for h, coverage in by_horizon.items():
            k = int(h) - 1
            assert coverage == pytest.approx(np.mean(test_error[:, k] <= intervals["half_width_deg"][c][k]), abs=2e-3)
            assert intervals["test"]["width_deg"][c][h] == pytest.approx(2 * intervals["half_width_deg"][c][k], abs=1e-3)


def test_int8_forecast_does_not_depend_on_batch_neighbours(exported, windows):
    """Static quantization: fixed activation scales, so batching (as the service does) changes nothing."""
    out, _ = exported
    session = ort.InferenceSession(str(out / "model.int8.onnx"), providers=["CPUExecutionProvider"])
    batch = session.run(None, {"window": windows.eval_windows[:64]})[0]
    alone = np.concatenate([session.run(None, {"window": windows.eval_windows[i : i + 1]})[0] for i in range(64)])
    np.testing.assert_allclose(alone, batch, atol=1e-4)


def test_export_is_byte_for_byte_repeatable(exported, checkpoint, windows, tmp_path):
    """Also from a retrained checkpoint, whose training took another number of seconds: the folder's
    checkpoint.pt is kept without them."""
    out, _ = exported
    again = tmp_path / "tiny" / "1"
    training = {**checkpoint.data_summary["training"], "seconds": checkpoint.data_summary["training"]["seconds"] + 1.0}
    export_checkpoint(replace(checkpoint, data_summary={**checkpoint.data_summary, "training": training}), again, windows, name="tiny")
    for name in ("model.onnx", "model.int8.onnx", "checkpoint.pt"):
        assert (again / name).read_bytes() == (out / name).read_bytes(), name
    first, second = (json.loads((d / "manifest.json").read_text()) for d in (out, again))
    assert first == second


BLOCKED_TORCH = """
import importlib.abc, json, sys
class NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this process")
sys.meta_path.insert(0, NoTorch())
import numpy as np
from kneecast.service.repository import ModelRepository
root, windows, out = sys.argv[1:4]
model = ModelRepository(root).load("tiny")
np.save(out, model.run(np.load(windows)))
print(json.dumps({"torch_imported": "torch" in sys.modules, "modules": sorted(m for m in sys.modules if "torch" in m)}))
"""


def test_onnxruntime_alone_loads_and_runs_it(exported, windows, tmp_path):
    out, _ = exported
    x = windows.eval_windows[:5]
    np.save(tmp_path / "x.npy", x)
    result = subprocess.run(
        [sys.executable, "-c", BLOCKED_TORCH, str(out.parent.parent), str(tmp_path / "x.npy"), str(tmp_path / "y.npy")],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.splitlines()[-1]) == {"torch_imported": False, "modules": []}
    session = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
    np.testing.assert_array_equal(np.load(tmp_path / "y.npy"), session.run(None, {"window": x})[0])
    assert ModelRepository(out.parent.parent).list() == [("tiny", [1])]


def test_export_refuses_too_few_parity_windows(checkpoint, windows, tmp_path):
    few = type(windows)(windows.eval_windows[:10], windows.eval_future_deg[:10], windows.calibration)
    with pytest.raises(ExportError, match="at least 256 evaluation windows, got 10"):
        export_checkpoint(checkpoint, tmp_path / "m" / "1", few)


@pytest.mark.parametrize("arch", sorted(ARCHITECTURES))
def test_every_zoo_model_exports(arch, dataset, windows, tmp_path):
    """Untrained compact models: parity and a loadable artifact, for each architecture."""
    torch.manual_seed(0)
    model = build(arch, dataset.shape, preset="compact")
    checkpoint = Checkpoint(arch, "compact", {}, dataset.schema, dataset.spec, dataset.normalizer, model.state_dict(),
                            data_summary=dataset.summary | {"seed": 0}, metrics={})
    manifest = export_checkpoint(checkpoint, tmp_path / arch / "1", windows)
    assert manifest["parity"]["max_abs_diff_deg"] <= 1e-3
    loaded = ModelRepository(tmp_path).load(arch, variant="int8")
    assert loaded.run(windows.eval_windows[:2]).shape == (2, SPEC.pred_len)


def test_int8_keeps_the_sensitive_nodes_fp32_and_uses_uint8_activations(exported):
    """The shipped static recipe (export/quantize.py): uint8 activations, per-channel int8 weights, and the
    nodes each keep_fp32 rule names left unquantized in the graph."""
    out, manifest = exported
    q = manifest["quantization"]
    assert (q["activation_type"], q["per_channel"], q["format"]) == ("uint8", True, "QDQ")
    kept = q["keep_fp32"]
    assert set(kept) == {"embeddings_and_head", "concat_input", "activation_product"}
    assert len(kept["embeddings_and_head"]) == 3  # encoder and decoder token convolutions, the head
    assert kept["concat_input"] and kept["activation_product"]  # DCF's output projections, q.k and a.v
    graph = onnx.load(str(out / "model.int8.onnx")).graph
    dequantized = {n.output[0] for n in graph.node if n.op_type == "DequantizeLinear"}
    by_name = {n.name: n for n in graph.node}
    for name in (n for names in kept.values() for n in names):
        assert not any(i in dequantized for i in by_name[name].input), name
    quantized = [n for n in graph.node if n.op_type == "MatMul" and any(i in dequantized for i in n.input)]
    assert quantized  # the rest is int8
    zero_points = [i for i in graph.initializer if i.name.endswith("_zero_point")]
    assert any(z.data_type == onnx.TensorProto.UINT8 for z in zero_points)


def test_openvino_parity_is_recorded(exported):
    pytest.importorskip("openvino")
    _, manifest = exported
    records = {r["variant"]: r for r in manifest["parity"]["runtimes"]}
    assert {"fp32", "int8"} <= set(records)
    assert records["fp32"]["passed"] and records["fp32"]["max_abs_diff_deg"] <= 1e-3
    assert records["int8"]["mae_delta_bound_deg"] == 0.05
    assert records["int8"]["passed"] == (records["int8"]["worst_mae_delta_deg"] <= 0.05)


def test_bundled_model_is_what_the_default_recipe_builds():
    """models/focalgatednet/1 is the output of `make model` at this commit: its manifest records the
    default recipe (the winning variant, served under the name the clients use) and the exact config
    the zoo builds for that architecture now, so a recipe or model change without a rebuild fails here."""
    from dataclasses import asdict

    from kneecast.export.bundled import Recipe
    from kneecast.training.models.config import ModelShape

    manifest = json.loads((REPO / "models" / "focalgatednet" / "1" / "manifest.json").read_text())
    recipe = Recipe()
    assert manifest["recipe"] == {"command": "make model", **asdict(recipe)}
    assert (manifest["name"], manifest["architecture"]) == ("focalgatednet", "focalgatednet-anchored-slope") == (recipe.name, recipe.arch)
    assert (manifest["channel_schema"], manifest["seq_len"], manifest["pred_len"]) == ("paper40", 128, 100)
    spec = WindowSpec(manifest["seq_len"], manifest["label_len"], manifest["pred_len"])
    shape = ModelShape(spec, n_channels=len(manifest["channels"]), target_index=manifest["config"]["target_index"])
    assert manifest["config"] == json.loads(json.dumps(asdict(build(recipe.arch, shape, preset=recipe.preset).config)))
    for folder in (REPO / "models").glob("*/*"):  # every bundled version keeps the checkpoint `kneecast adapt` starts from
        listed = json.loads((folder / "manifest.json").read_text())["checkpoint"]
        assert Checkpoint.load(folder / listed["path"]).state_dict, folder


def test_export_warns_about_a_model_worse_than_a_floor_and_strict_refuses(tmp_path, checkpoint):
    # one epoch of the plain model on a few hundred windows: far behind holding the last value
    worse = checkpoint.metrics["validation"]["worse_than_floor"]
    assert {w["floor"] for w in worse} == {"persistence", "constant-velocity"}
    assert all(w["model_mae_deg"] > w["floor_mae_deg"] for w in worse)
    path = tmp_path / "weak.pt"
    checkpoint.save(path)
    command = [sys.executable, "-m", "kneecast", "export", str(path), "--no-int8"]
    refused = subprocess.run([*command, "--out", str(tmp_path / "strict" / "1"), "--strict"], cwd=REPO,
                             capture_output=True, text=True)
    assert refused.returncode != 0 and "--strict" in refused.stderr and "nothing written" in refused.stderr
    assert not (tmp_path / "strict").exists()
    warned = subprocess.run([*command, "--out", str(tmp_path / "warned" / "1")], cwd=REPO, capture_output=True,
                            text=True, check=True)
    assert "IS WORSE THAN PERSISTENCE AT 1 MS ON ITS OWN VALIDATION DATA" in warned.stderr
    manifest = json.loads((tmp_path / "warned" / "1" / "manifest.json").read_text())
    assert manifest["metrics"]["validation"]["worse_than_floor"] == json.loads(json.dumps(worse))


def test_a_model_that_is_its_floor_is_not_flagged(dataset):
    from kneecast.training.evaluate import against_floors

    # the anchored variant starts as persistence plus no velocity: equal to a floor is not worse than it
    untrained = build("focalgatednet-anchored-slope", dataset.shape, **TINY)
    check = against_floors(untrained, dataset, "val", limit=256)
    assert check["split"] == "val" and check["windows"] == 256
    assert not [w for w in check["worse_than_floor"] if w["floor"] == "persistence"]
