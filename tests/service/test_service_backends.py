"""The inference backends (service/backends.py): onnxruntime and the optional OpenVINO behind one
`run(windows)`; a real server on each; and the serving install without OpenVINO saying what to install."""

from __future__ import annotations

import subprocess
import sys

import httpx
import numpy as np
import pytest

from kneecast.gait.synth import generate_trials
from kneecast.service.background import BackgroundServer
from kneecast.service.backends import BackendUnavailable
from kneecast.service.engine import load_model
from kneecast.service.settings import Settings
from tests.common import REPO



@pytest.fixture(scope="module")
def windows() -> np.ndarray:
    data = generate_trials(subjects=1, minutes=0.1, seed=3, modes=("levelground",))[0].data
    return np.ascontiguousarray(np.stack([data[s : s + 128] for s in range(0, 1600, 100)]), dtype=np.float32)


@pytest.fixture(scope="module")
def reference(windows) -> np.ndarray:
    return load_model(Settings(), "focalgatednet").run(windows)


def test_onnxruntime_refuses_bf16_naming_the_runtime_that_serves_it():
    with pytest.raises(BackendUnavailable, match="variant bf16 is served by --runtime openvino only"):
        load_model(Settings(variant="bf16"), "focalgatednet")


@pytest.mark.parametrize("variant, bound_deg", [("fp32", 1e-3), ("bf16", 1.0), ("int8", 3.0)])
def test_openvino_matches_onnxruntime_and_ignores_batch_neighbours(windows, reference, variant, bound_deg):
    """fp32 within the export's 1e-3 deg; bf16 and int8 within a loose bound of the fp32 graph (their
    accuracy bound is the export's MAE check); every window's forecast the same alone or in a batch."""
    ov = pytest.importorskip("openvino")
    if variant == "bf16" and "BF16" not in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        # e.g. AMD EPYC Zen 2 (no AVX512-BF16, no AMX): the start is refused, naming what the CPU lacks
        with pytest.raises(BackendUnavailable, match="variant bf16 needs a CPU with bfloat16 support"):
            load_model(Settings(runtime="openvino", variant=variant), "focalgatednet")
        return
    model = load_model(Settings(runtime="openvino", variant=variant), "focalgatednet")
    assert (model.runtime, model.variant) == ("openvino", variant)
    batch = model.run(windows)
    assert batch.shape == reference.shape and np.abs(batch - reference).max() <= bound_deg
    alone = np.concatenate([model.run(windows[i : i + 1]) for i in range(len(windows))])
    np.testing.assert_allclose(alone, batch, atol=1e-4 if variant != "bf16" else 1e-2)
    if variant == "int8":  # the same QDQ file as onnxruntime's int8: the same int8 arithmetic, up to rounding
        ort_int8 = load_model(Settings(variant="int8"), "focalgatednet").run(windows)
        assert np.abs(batch - ort_int8).max() <= 0.5


def test_a_real_server_on_openvino_answers_predict(windows):
    pytest.importorskip("openvino")
    with BackgroundServer(Settings(runtime="openvino", warmup_runs=1)) as server:
        model = server.runtime.pick("focalgatednet")
        assert model.model.runtime == "openvino"
        r = httpx.post(f"{server.url}/predict", json={"windows": windows[:2].tolist(), "trajectory": True}, timeout=30)
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["trajectory"], model.model.run(windows[:2]), atol=1e-4, rtol=0)


BLOCKED_OPENVINO = """
import importlib.abc, sys
class NoOpenVINO(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "openvino" or name.startswith("openvino."):
            raise ImportError("openvino is not installed")
sys.meta_path.insert(0, NoOpenVINO())
from kneecast.cli import main
sys.exit(main(["serve", "--runtime", "openvino", "--port", "0"]))
"""


def test_serving_install_without_openvino_says_what_to_install():
    result = subprocess.run([sys.executable, "-c", BLOCKED_OPENVINO], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "pip install 'kneecast[openvino]'" in result.stderr and "refusing to start" in result.stderr


def test_a_variant_that_failed_its_export_parity_is_refused_naming_the_manifest(tmp_path):
    pytest.importorskip("openvino")
    import json
    import shutil

    shutil.copytree(REPO / "models" / "focalgatednet", tmp_path / "focalgatednet")
    path = tmp_path / "focalgatednet" / "1" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["parity"]["runtimes"] = [{"runtime": "openvino", "variant": "int8", "reference": "onnxruntime fp32",
                                       "max_abs_diff_deg": 2.0, "worst_mae_delta_deg": 0.2, "mae_delta_bound_deg": 0.05,
                                       "passed": False}]
    path.write_text(json.dumps(manifest))
    with pytest.raises(BackendUnavailable, match=r"manifest.json: openvino int8 failed its parity check at export "
                                                 r"\(worst MAE delta 0.2 deg > bound 0.05\)"):
        load_model(Settings(model_repository=tmp_path, runtime="openvino", variant="int8"), "focalgatednet")
    assert load_model(Settings(model_repository=tmp_path, runtime="openvino"), "focalgatednet").variant == "fp32"


def test_runtime_auto_times_the_admitted_candidates_and_says_what_it_chose(windows):
    pytest.importorskip("openvino")
    with BackgroundServer(Settings(runtime="auto", variant="auto", warmup_runs=1)) as server:
        listed = {m["name"]: m for m in httpx.get(f"{server.url}/v1/models").json()["models"]}
        metrics = httpx.get(f"{server.url}/metrics").text
        served = server.runtime.pick("focalgatednet").model
        r = httpx.post(f"{server.url}/predict", json={"windows": windows[:2].tolist(), "trajectory": True}, timeout=30)
    synthetic, real = listed["focalgatednet"]["runtime"], listed["focalgatednet-biomechzoo"]["runtime"]
    assert synthetic["by"] == "auto" and synthetic["chosen"] == f"{served.runtime} {served.variant}"
    assert [(c["runtime"], c["variant"]) for c in synthetic["candidates"]] == [
        ("onnxruntime", "fp32"), ("onnxruntime", "int8"), ("openvino", "fp32"), ("openvino", "bf16"), ("openvino", "int8")]
    timed = {f"{c['runtime']} {c['variant']}": c["loaded_ms_per_window"] for c in synthetic["candidates"] if c["refused"] is None}
    assert "onnxruntime fp32" in timed and all(ms > 0 for ms in timed.values())
    assert timed[synthetic["chosen"]] == min(timed.values()) or synthetic["chosen"] == "onnxruntime fp32"
    assert {c["variant"]: c["refused"] for c in real["candidates"] if c["runtime"] == "onnxruntime"}["int8"].startswith("int8 moves the MAE")
    assert f'kneecast_model_info{{model="focalgatednet",runtime="{served.runtime}",variant="{served.variant}",version="1"}} 1.0' in metrics
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["trajectory"], served.run(windows[:2]), atol=1e-4, rtol=0)


def test_a_pinned_runtime_says_so():
    model = load_model(Settings(), "focalgatednet")
    assert (model.runtime, model.variant, model.choice.by, model.choice.candidates) == ("onnxruntime", "fp32", "pinned", [])
