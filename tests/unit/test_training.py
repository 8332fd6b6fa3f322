"""Training core: floors, metrics, the data pipeline, determinism and resume.

Uses a two-channel toy recording built here (an "EMG" that leads a sinusoidal knee) so every expected
number can be worked out by hand; the full synthetic benchmark is exercised by test_training_experiment.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from kneecast.gait.recording import Trial
from kneecast.gait.schema import Channel, ChannelSchema
from kneecast.gait.windows import WindowSpec
from kneecast.training.data import DataConfig, build_dataset
from kneecast.training.evaluate import evaluate, horizon_metrics, metrics
from kneecast.training.train import TrainConfig, fit, train_model
from kneecast.training.zoo import ModelShape, build
from tests.common import REPO

SCHEMA = ChannelSchema("toy", 1000.0, (Channel("emg", "emg", "mV", 1000.0), Channel("knee", "gon", "deg", 1000.0)), "knee")
SPEC = WindowSpec(seq_len=64, label_len=32, pred_len=40)


def toy_trial(knee: np.ndarray, subject: str = "S1", name: str = "toy") -> Trial:
    emg = np.roll(knee, -50)  # leads the knee by 50 ms
    return Trial(np.stack([emg, knee], 1).astype(np.float32), SCHEMA, subject, "levelground", name, 1000.0)


def sine_trial(n: int = 12000, subject: str = "S1") -> Trial:
    t = np.arange(n) / 1000.0
    return toy_trial(30 + 30 * np.sin(2 * np.pi * t / 1.1), subject)


# --- floors ---------------------------------------------------------------------------------------

def test_floors_on_a_ramp_are_exact_where_they_should_be():
    slope = 0.01  # degrees per sample (10 deg/s)
    dataset = build_dataset([toy_trial(5 + slope * np.arange(6000))], SPEC, DataConfig(eval_stride=7))
    cv, _, true = evaluate(build("constant-velocity", dataset.shape), dataset)
    assert cv["at"]["40"]["mae"] < 1e-3  # a line is extrapolated exactly
    persistence, pred, true = evaluate(build("persistence", dataset.shape), dataset)
    assert np.allclose(pred, pred[:, :1], atol=1e-4)  # one value held over the horizon...
    x, _ = dataset.test.batch([0])
    assert pred[0, 0] == pytest.approx(dataset.to_degrees(x[0, -1, 1]), abs=1e-4)  # ...the last one seen
    for h in ("1", "20", "40"):  # lagging a ramp by h samples costs slope * h
        assert persistence["at"][h]["mae"] == pytest.approx(slope * int(h), rel=1e-3)


def test_floors_have_no_parameters_and_training_skips_them():
    dataset = build_dataset([sine_trial()], SPEC, DataConfig(train_stride=50, eval_stride=50))
    for arch in ("persistence", "constant-velocity"):
        model, log = fit(arch, dataset, config=TrainConfig(progress=False))
        assert sum(p.numel() for p in model.parameters()) == 0 and log["runs"][0]["epochs"] == 0


def test_keep_untrained_never_ends_worse_than_the_floor_the_model_starts_as():
    """A diverging lr wrecks the anchored model; with epoch 0 in the selection the untrained model, which
    is persistence, is what comes back, and without it the wrecked one does."""
    dataset = build_dataset([sine_trial()], SPEC, DataConfig(train_stride=50, eval_stride=50))
    tiny = dict(d_model=16, n_heads=2, d_ff=32, e_layers=1)
    wild = dict(epochs=1, lr=10.0, max_train_windows=64, progress=False, overrides=tiny)
    floor, _ = fit("persistence", dataset, config=TrainConfig(progress=False))
    kept, log = fit("focalgatednet-anchored-slope", dataset, config=TrainConfig(keep_untrained=True, **wild))
    wrecked, _ = fit("focalgatednet-anchored-slope", dataset, config=TrainConfig(keep_untrained=False, **wild))
    x = torch.from_numpy(dataset.test.batch(list(range(8)))[0])
    with torch.no_grad():
        torch.testing.assert_close(kept(x), floor(x), atol=1e-5, rtol=0)
        assert (wrecked(x) - floor(x)).abs().max() > 1e-2
    assert [e["epoch"] for e in log["runs"][0]["history"]] == [0, 1]


# --- metrics ------------------------------------------------------------------------------------

def test_metrics_match_hand_computation():
    m = metrics(np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0, 5.0]))
    assert m["mae"] == pytest.approx(1.0)
    assert m["rmse"] == pytest.approx(np.sqrt(5 / 3))
    assert m["mape"] == pytest.approx((1 / 2 + 0 + 2 / 5) / 3)
    assert m["r2"] == pytest.approx(100 * (1 - 5 / 6))  # SS_res 5, SS_tot 6


def test_mape_guards_near_zero_angles():
    # |error| 0.5 at a true angle of 0.01 deg: the 1-degree floor makes it 0.5, not 50
    assert metrics(np.array([0.51]), np.array([0.01]))["mape"] == pytest.approx(0.5)


def test_horizons_average_over_steps_and_pick_the_step():
    true = np.zeros((3, 100)) + 10
    pred = true + np.arange(1, 101)  # error at step k is k degrees
    out = horizon_metrics(pred, true, 1000.0)
    for h in (1, 20, 40, 60, 80, 100):
        assert out["at"][str(h)]["mae"] == pytest.approx(h)
        assert out["avg"][str(h)]["mae"] == pytest.approx((h + 1) / 2)  # mean of 1..h
    with pytest.raises(ValueError, match="beyond pred_len"):
        horizon_metrics(pred[:, :50], true[:, :50], 1000.0)


# --- data ---------------------------------------------------------------------------------------

def test_dataset_normalises_on_train_only_and_windows_stay_in_their_split():
    knee = np.concatenate([np.full(8000, 10.0), np.full(2000, 50.0)])  # the test part differs
    dataset = build_dataset([toy_trial(knee + np.random.default_rng(0).normal(0, 1, 10000))], SPEC)
    assert dataset.normalizer.mean[1] == pytest.approx(10.0, abs=0.1)  # train frames 0..7000 only
    assert dataset.summary["windows"]["train"] == 7000 - SPEC.span + 1
    _, true = dataset.test.batch(range(len(dataset.test)))
    assert dataset.to_degrees(true).min() > 45  # test windows never reach back into train


def test_loso_holds_a_subject_out_and_bad_input_is_named():
    trials = [sine_trial(subject="S1"), sine_trial(subject="S2")]
    dataset = build_dataset(trials, SPEC, DataConfig(protocol="loso", subject="S2", eval_stride=100))
    assert dataset.summary["held_out"] == ["S2"] and len(dataset.test) == (12000 - SPEC.span) // 100 + 1
    bad = sine_trial()
    bad.data[123, 0] = np.nan
    with pytest.raises(ValueError, match="frame 123 channel 'emg'"):
        build_dataset([bad], SPEC)
    with pytest.raises(ValueError, match="subject 'S9' is not in the data"):
        build_dataset(trials, SPEC, DataConfig(subject="S9"))


# --- models -------------------------------------------------------------------------------------

@pytest.mark.parametrize("arch", ["lstm", "gru", "dlinear", "nlinear"])
def test_models_follow_the_interface_and_every_parameter_learns(arch):
    shape = ModelShape(SPEC, 2, 1)
    model = build(arch, shape)
    x = torch.randn(5, SPEC.seq_len, 2)
    out = model(x)
    assert out.shape == (5, SPEC.pred_len)
    out.square().mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    model.eval()
    assert torch.allclose(model(x[2:3]), model(x)[2:3], atol=1e-5)  # no dependence on batch neighbours


def test_models_do_not_import_the_zoo_and_the_zoo_imports_no_model():
    """No import cycle: each model module loads on its own, and importing the zoo loads none of them."""
    from kneecast.training.zoo import ARCHITECTURES

    modules = sorted({spec.split(":")[0] for spec in ARCHITECTURES.values()})
    code = ("import sys, importlib\n"
            "import kneecast.training.zoo\n"
            "assert not [m for m in sys.modules if m.startswith('kneecast.training.models.') and m != 'kneecast.training.models.config'], sys.modules\n"
            "del sys.modules['kneecast.training.zoo']\n"
            f"for name in {modules!r}:\n"
            "    importlib.import_module(name)\n"
            "assert 'kneecast.training.zoo' not in sys.modules, 'a model imports the zoo'\n")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, capture_output=True, text=True)


# --- training -----------------------------------------------------------------------------------


def test_training_learns_and_is_deterministic_given_a_seed():
    dataset = build_dataset([sine_trial()], SPEC, DataConfig(train_stride=5, eval_stride=50))
    first, log = fit("nlinear", dataset, config=TrainConfig(epochs=3, progress=False))
    again, _ = fit("nlinear", dataset, config=TrainConfig(epochs=3, progress=False))
    other, _ = fit("nlinear", dataset, config=TrainConfig(epochs=3, seed=1, progress=False))
    history = log["runs"][0]["history"]
    assert history[-1]["val_loss"] < history[0]["val_loss"]
    # epoch 0 is the untrained model (keep_untrained), then the default rate decays by 0.8 per epoch
    assert [h["lr"] for h in history] == pytest.approx([0.0, 1e-3, 8e-4, 6.4e-4])
    assert log["runs"][0]["stopped"] in ("epochs", "patience")
    for name, value in first.state_dict().items():
        assert torch.equal(value, again.state_dict()[name])
    assert any(not torch.equal(v, other.state_dict()[k]) for k, v in first.state_dict().items())


def test_a_budget_stops_training_between_epochs_and_says_so():
    dataset = build_dataset([sine_trial()], SPEC, DataConfig(train_stride=5, eval_stride=50))
    _, log = fit("lstm", dataset, config=TrainConfig(epochs=50, patience=50, runs=3, budget_min=1e-4, progress=False))
    assert len(log["runs"]) == 1, "no further run starts once the budget is spent"
    assert log["runs"][0]["stopped"] == "budget" and log["runs"][0]["epochs"] == 1
    _, log = fit("nlinear", dataset, config=TrainConfig(epochs=2, budget_min=0, progress=False))
    assert log["runs"][0]["stopped"] == "epochs" and log["runs"][0]["epochs"] == 2


def test_runs_keep_the_best_by_validation():
    dataset = build_dataset([sine_trial()], SPEC, DataConfig(train_stride=20, eval_stride=50))
    _, log = fit("lstm", dataset, config=TrainConfig(epochs=1, runs=3, max_train_windows=128, progress=False))
    losses = [r["val_loss"] for r in log["runs"]]
    assert len(losses) == 3 and log["best_val_loss"] == min(losses) and log["best_run"] == int(np.argmin(losses))


def test_an_interrupted_training_resumes_to_the_same_weights(tmp_path):
    args = ["lstm", "--data", "synthetic", "--subjects", "1", "--minutes", "0.2", "--seq-len", "32",
            "--label-len", "16", "--pred-len", "20", "--epochs", "3", "--max-train-windows", "512",
            "--train-stride", "10", "--eval-stride", "200", "--no-progress"]
    out = tmp_path / "lstm.pt"
    state = Path(str(out) + ".state")
    command = [sys.executable, "-m", "kneecast", "train", *args, "--out", str(out)]
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not state.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    process.kill()
    process.wait()
    assert state.exists() and not out.exists(), "the run was not interrupted after its first epoch"
    epochs_done = torch.load(state, weights_only=False)["current"]["epoch"]
    assert 1 <= epochs_done < 3
    subprocess.run(command, cwd=REPO, check=True, capture_output=True)
    assert out.exists() and not state.exists()

    from kneecast.training.checkpoint import Checkpoint
    from kneecast.training.data import load_trials

    resumed = Checkpoint.load(out)
    reference = train_model("lstm", load_trials(DataConfig(subjects=1, minutes=0.2)), WindowSpec(32, 16, 20),
                            config=TrainConfig(epochs=3, max_train_windows=512, progress=False),
                            data=DataConfig(train_stride=10, eval_stride=200), source="synthetic")
    assert resumed.data_summary["training"]["runs"][0]["epochs"] == 3
    # Same epochs, same order, same dropout: equal up to the last bits that oneDNN's multi-threaded
    # LSTM reductions may order differently (~1e-8); a resume that restarted or skipped an epoch
    # would be off by orders of magnitude more.
    diffs = {k: (v - resumed.state_dict[k]).abs().max().item() for k, v in reference.state_dict.items()}
    assert max(diffs.values()) < 1e-6, (epochs_done, diffs)
    losses = [[e["train_loss"], e["val_loss"]] for e in resumed.data_summary["training"]["runs"][0]["history"] if e["epoch"]]
    expected = [[e["train_loss"], e["val_loss"]] for e in reference.data_summary["training"]["runs"][0]["history"] if e["epoch"]]
    assert np.allclose(losses, expected, rtol=1e-5)
