"""Training on any recording from the command line: text files at 100 Hz end to end, the data
configuration travelling in the checkpoint to export, the generated flags, and the error cases."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kneecast.cli import build_parser
from kneecast.gait.windows import WindowSpec
from kneecast.training.config import DataConfig, ExperimentConfig, TrainConfig, given
from kneecast.training.data import load_trials
from tests.common import BIOMECHZOO, REPO

RATE_HZ = 100

SCHEMA = {
    "name": "knee100",
    "sample_rate_hz": RATE_HZ,
    "target": {"channel": "knee_sagittal", "knee_flexion": "positive"},
    "channels": [
        {"name": "vastuslateralis", "group": "emg", "unit": "mV", "rate_hz": RATE_HZ},
        {"name": "knee_sagittal", "group": "gon", "unit": "deg", "rate_hz": RATE_HZ},
    ],
}


def write_recording(folder: Path, name: str = "walk.csv", seconds: float = 60.0, phase: float = 0.0) -> Path:
    """A 100 Hz CSV whose knee is stored flexion-negative (as some goniometers do), EMG leading it."""
    t = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
    knee = 30 + 30 * np.sin(2 * np.pi * t / 1.1 + phase)
    emg = np.roll(knee, -5) / 100
    path = folder / name
    path.write_text("Knee,VL\n" + "\n".join(f"{-k:.4f},{e:.5f}" for k, e in zip(knee, emg)) + "\n")
    return path


def write_format(folder: Path, **changes) -> Path:
    """The format and its schema in `folder`; the format names the schema by a path relative to itself."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "knee100.json").write_text(json.dumps(SCHEMA))
    fmt = {"schema": "knee100.json", "delimiter": ",", "header_lines": 1, "names_line": 0, "sample_rate_hz": RATE_HZ,
           "channels": {"vastuslateralis": "VL", "knee_sagittal": "Knee"}, "knee_flexion": "negative", **changes}
    (folder / "fmt.json").write_text(json.dumps(fmt))
    return folder / "fmt.json"


def kneecast(*args: str, cwd: Path = REPO, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "kneecast", *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    if check:
        assert result.returncode == 0, result.stderr
    return result


def test_a_100_hz_text_recording_trains_and_exports_end_to_end_with_horizons_in_ms(tmp_path):
    recording = write_recording(tmp_path)
    fmt = write_format(tmp_path / "formats")
    checkpoint = tmp_path / "knee100.pt"
    out = kneecast("train", "nlinear", "--data", str(recording), "--format", str(fmt), "--seq-len", "20",
                   "--label-len", "10", "--pred-len", "10", "--epochs", "1", "--max-train-windows", "256",
                   "--lr", "1e-3", "--no-progress", "--out", str(checkpoint))
    # One step is 10 ms at 100 Hz: the 1 ms horizon does not exist there, 10 ms does.
    assert list(json.loads(out.stdout)["test_at_step_h"]) == ["10", "20", "40", "60", "80", "100"]

    from kneecast.training.checkpoint import Checkpoint

    saved = Checkpoint.load(checkpoint)
    assert saved.data == DataConfig(data=(str(recording),), format=str(fmt))
    assert saved.schema.sample_rate_hz == RATE_HZ and saved.data_summary["source"] == str(recording)

    # export rebuilds the test split from the checkpoint alone: no data flags, from another directory
    model_dir = tmp_path / "models" / "knee100" / "1"
    kneecast("export", str(checkpoint), "--out", str(model_dir), "--name", "knee100", cwd=tmp_path)
    from kneecast.service.repository import ModelRepository

    model = ModelRepository(tmp_path / "models").load("knee100", variant="int8")
    assert model.sample_rate_hz == RATE_HZ and model.horizons_ms == [10.0 * k for k in range(1, 11)]
    assert set(model.manifest.quantization.accuracy["per_horizon_ms"]) == {"10", "20", "40", "60", "80", "100"}
    assert model.manifest.target.knee_flexion == "positive" and model.manifest.training_data.source == str(recording)
    forecast = model.run(np.zeros((2, 20, 2), np.float32))
    assert forecast.shape == (2, 10)


def test_knee_sign_schema_override_and_a_directory_of_text_files(tmp_path):
    folder = tmp_path / "recordings"
    folder.mkdir()
    for i, name in enumerate(("s1.csv", "s2.csv")):
        write_recording(folder, name, seconds=5, phase=i)
    (folder / "README.md").write_text("not a recording")
    fmt = write_format(tmp_path / "formats")
    trials = load_trials(DataConfig(data=(str(folder),), format=str(fmt)))
    assert [t.subject for t in trials] == ["recordings"] * 2 and all(t.sample_rate_hz == RATE_HZ for t in trials)
    by_name = load_trials(DataConfig(data=(str(folder),), format=str(write_format(tmp_path / "f2", subject="^(?P<subject>s\\d)$"))))
    assert [t.subject for t in by_name] == ["s1", "s2"]  # the format's subject regex: two people
    (tmp_path / "f3").mkdir()
    (tmp_path / "f3" / "people.csv").write_text("file,subject\ns1.csv,P7\ns2,P7\n")
    assert {t.subject for t in load_trials(DataConfig(data=(str(folder),), format=str(write_format(tmp_path / "f3", subject="people.csv"))))} == {"P7"}
    with pytest.raises(ValueError, match=r"f4/fmt.json: the format's subject rule \"\^walk_\(\?P<subject>\\d\+\)\$\" matches none of the 2 file\(s\) \(e.g. 's1'\)"):
        load_trials(DataConfig(data=(str(folder),), format=str(write_format(tmp_path / "f4", subject="^walk_(?P<subject>\\d+)$"))))
    assert trials[0].target.mean() > 20  # stored negative (mean -30), now flexion positive
    flipped = load_trials(DataConfig(data=(str(folder / "s1.csv"),), format=str(fmt), knee_flexion="positive"))
    assert flipped[0].target.mean() < -20  # the flag overrides the format's sign
    with pytest.raises(ValueError, match=r"knee100.json: no such schema file"):
        load_trials(DataConfig(data=(str(folder),), format=str(fmt), schema=str(tmp_path / "knee100.json")))


def test_wrong_or_missing_format_is_a_clear_error_naming_file_and_column(tmp_path):
    recording = write_recording(tmp_path, seconds=2)
    result = kneecast("train", "nlinear", "--data", str(recording), "--out", str(tmp_path / "x.pt"), check=False)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert f"{recording}: delimited-text recordings need --format FORMAT" in result.stderr and "data inspect" in result.stderr
    fmt = write_format(tmp_path / "formats", channels={"vastuslateralis": "VM", "knee_sagittal": "Knee"})
    with pytest.raises(ValueError, match=r"walk\.csv: missing column 'VM' \(has \['Knee', 'VL'\]\)"):
        load_trials(DataConfig(data=(str(recording),), format=str(fmt)))
    with pytest.raises(ValueError, match=r"nope\.json: no such format file \(bundled formats: .*uci_lowerlimb.*\)"):
        load_trials(DataConfig(data=(str(recording),), format=str(tmp_path / "nope.json")))
    (tmp_path / "formats" / "fmt.json").write_text(json.dumps({"schema": "knee100.json", "channels": {}}))
    with pytest.raises(ValueError, match=r"fmt\.json: format lacks the required keys \['knee_flexion'\]"):
        load_trials(DataConfig(data=(str(recording),), format=str(fmt)))
    with pytest.raises(ValueError, match=r"nowhere: no such file or directory"):
        load_trials(DataConfig(data=(str(tmp_path / "nowhere"),)))
    with pytest.raises(ValueError, match=r"'synthetic' cannot be mixed"):
        load_trials(DataConfig(data=("synthetic", str(recording))))




def test_c3d_recordings_train_with_emg_envelopes_and_the_manifest_carries_them(tmp_path):
    if not BIOMECHZOO.is_dir():
        pytest.skip(f"{BIOMECHZOO} is absent (the real recordings live in ../shared/data/real/)")
    files = [str(p) for p in sorted(BIOMECHZOO.glob("Straight_HC03[08]*.c3d"))]
    checkpoint = tmp_path / "zoo.pt"
    kneecast("train", "nlinear", "--data", *files, "--format", "biomechzoo", "--emg-envelope", "--protocol", "loso", "--seq-len", "64",
             "--label-len", "32", "--pred-len", "20", "--epochs", "1", "--max-train-windows", "256", "--lr", "1e-3",
             "--no-progress", "--out", str(checkpoint))
    model_dir = tmp_path / "models" / "zoo" / "1"
    kneecast("export", str(checkpoint), "--out", str(model_dir), "--name", "zoo", "--no-int8", cwd=tmp_path)
    from kneecast.gait.transforms import emg_envelope
    from kneecast.service.repository import ModelRepository

    model = ModelRepository(tmp_path / "models").load("zoo")
    emg = [c["name"] for c in model.channels if c["group"] == "emg"]
    assert emg and model.manifest.preprocessing == emg_envelope(emg, model.sample_rate_hz)
    without = load_trials(DataConfig(data=tuple(files[:1]), format="biomechzoo"))[0].data
    filtered = load_trials(DataConfig(data=tuple(files[:1]), format="biomechzoo", emg_envelope=True))[0].data
    emg_columns = [model.channel_names.index(name) for name in emg]
    assert (filtered[:, emg_columns] >= -1e-6).all() and not np.allclose(filtered[:, emg_columns], without[:, emg_columns])


def test_a_broken_c3d_file_is_a_clear_error_naming_it(tmp_path):
    (tmp_path / "Straight_HC001A01.c3d").write_bytes(b"\x02P")
    with pytest.raises(ValueError, match=r"Straight_HC001A01\.c3d: not a readable C3D file"):
        load_trials(DataConfig(data=(str(tmp_path),), format="biomechzoo"))
    with pytest.raises(ValueError, match=r"Straight_HC001A01\.c3d: C3D recordings need --format FORMAT .*data inspect"):
        load_trials(DataConfig(data=(str(tmp_path),)))
    with pytest.raises(ValueError, match=r"--format uci_lowerlimb is a text format"):
        load_trials(DataConfig(data=(str(tmp_path),), format="uci_lowerlimb"))


def test_export_of_a_checkpoint_without_data_configuration_is_a_clear_error(tmp_path):
    import torch

    from kneecast.gait.synth import generate_trials
    from kneecast.gait.windows import WindowSpec
    from kneecast.training.train import train_model

    trials = generate_trials(subjects=1, minutes=0.1, seed=0)
    checkpoint = train_model("persistence", trials, WindowSpec(32, 16, 20), data=DataConfig(subjects=1, minutes=0.1),
                             config=TrainConfig(progress=False), out_checkpoint=tmp_path / "p.pt")
    assert checkpoint.rebuild_dataset().summary["windows"] == checkpoint.data_summary["windows"]
    payload = torch.load(tmp_path / "p.pt", weights_only=False)
    del payload["data"]  # as written before checkpoints kept it
    torch.save(payload, tmp_path / "old.pt")
    result = kneecast("export", str(tmp_path / "old.pt"), "--out", str(tmp_path / "m" / "1"), check=False)
    assert result.returncode != 0 and "Traceback" not in result.stderr
    assert "old.pt: this checkpoint records no data configuration" in result.stderr


def test_flags_are_generated_from_every_config_field():
    parser = build_parser()
    args = parser.parse_args(["train", "lstm", "--out", "x.pt", "--data", "a.txt", "b.txt", "--format", "f.json",
                              "--knee-flexion", "negative", "--val-frac", "0.2", "--lr-decay", "0.7", "--no-progress"])
    assert given(args, DataConfig) == {"data": ("a.txt", "b.txt"), "format": "f.json", "knee_flexion": "negative",
                                       "val_frac": 0.2}
    assert given(args, TrainConfig) == {"lr_decay": 0.7, "progress": False}
    help_text = parser._subparsers._group_actions[0].choices["train"].format_help()
    flagged = [f for f in (*DataConfig.__dataclass_fields__, *TrainConfig.__dataclass_fields__) if f != "overrides"]
    assert all(f"--{name.replace('_', '-')}" in help_text for name in flagged)
    args = parser.parse_args(["experiment", "--out", "r", "--archs", "nlinear,lstm", "gru", "--seq-len", "64",
                              "--eval-stride", "5", "--epochs", "2"])
    changes = {k: v for cls in (ExperimentConfig, DataConfig, WindowSpec, TrainConfig) for k, v in given(args, cls).items()}
    config = ExperimentConfig().with_(**changes)
    assert config.archs == ("nlinear", "lstm", "gru") and config.spec.seq_len == 64
    assert config.data_config.eval_stride == 5 and config.data_config.train_stride == 1 and config.train.epochs == 2
