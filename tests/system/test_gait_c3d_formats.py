"""Another lab's C3D files, written here with ezc3d: unnamed EMG in volts at 1500 Hz, the knee at 150 Hz,
its own file names. They train and evaluate through the CLI with nothing but a format file; the clock
change is causal and checked against known signals; bad input is a clear error naming file and label."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kneecast.gait.c3d import ANTIALIAS_CUTOFF, C3DFormat, load_c3d, on_clock, scan_c3d
from kneecast.training.config import DataConfig
from kneecast.training.data import load_trials

ezc3d = pytest.importorskip("ezc3d")
ANALOG_HZ, POINT_HZ, CLOCK_HZ = 1500, 150, 1000
SCHEMA = {
    "name": "lab3emg", "sample_rate_hz": CLOCK_HZ, "target": {"channel": "knee_sagittal", "knee_flexion": "positive"},
    "channels": [{"name": f"emg{i}", "group": "emg", "unit": "mV", "rate_hz": CLOCK_HZ} for i in (1, 2, 3)]
    + [{"name": "knee_sagittal", "group": "gon", "unit": "deg", "rate_hz": POINT_HZ}],
}
FORMAT = {
    "format": "c3d", "schema": "schema/lab3emg.json", "knee_flexion": "negative",
    "subject": "^walkNorm_(?P<subject>NP\\d+)a\\d+$",
    "channels": {"emg1": {"analog": "EMG1.v"}, "emg2": {"analog": "EMG2.v"}, "emg3": {"analog": "EMG3.v"},
                 "knee_sagittal": {"point": "RKneeAngles", "component": "x"}},
}


def write_c3d(path: Path, seconds: float = 8.0, phase: float = 0.0, emg_volts: float = 1e-4, dead: int | None = None,
              units: str = "V") -> Path:
    """A walking-like recording: the knee (flexion stored negative, in degrees) at 150 Hz and three raw
    EMG channels in volts at 1500 Hz whose bursts lead the knee; `dead` makes one channel a
    disconnected input (1 uV of noise)."""
    rng = np.random.default_rng(int(phase * 100))
    n_points = int(seconds * POINT_HZ)
    t_points = np.arange(n_points) / POINT_HZ
    t_analog = np.arange(n_points * ANALOG_HZ // POINT_HZ) / ANALOG_HZ
    knee = 30 + 28 * np.sin(2 * np.pi * t_points / 1.1 + phase)
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [POINT_HZ]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = ("RKneeAngles", "RHipAngles")
    c3d.add_parameter("POINT", "ANGLES", ["RKneeAngles", "RHipAngles"])
    c3d.add_parameter("POINT", "ANGLE_UNITS", ["deg"])
    points = np.zeros((4, 2, n_points))
    points[0, 0], points[0, 1], points[3] = -knee, 20 * np.sin(2 * np.pi * t_points / 1.1), 1.0
    c3d["data"]["points"] = points
    c3d["parameters"]["ANALOG"]["RATE"]["value"] = [ANALOG_HZ]
    c3d["parameters"]["ANALOG"]["LABELS"]["value"] = ("EMG1.v", "EMG2.v", "EMG3.v", "Force.Fz")
    c3d["parameters"]["ANALOG"]["UNITS"]["value"] = (units, units, units, "N")
    analogs = np.empty((1, 4, len(t_analog)))
    for k in range(3):
        burst = 0.5 + 0.5 * np.sin(2 * np.pi * (t_analog + 0.05 * (k + 1)) / 1.1 + phase)
        analogs[0, k] = emg_volts * burst * rng.standard_normal(len(t_analog))
    if dead is not None:
        analogs[0, dead] = 1e-6 * rng.standard_normal(len(t_analog))
    analogs[0, 3] = 700 + rng.standard_normal(len(t_analog))
    c3d["data"]["analogs"] = analogs
    path.parent.mkdir(parents=True, exist_ok=True)
    c3d.write(str(path))
    return path


def write_format(folder: Path, **changes) -> Path:
    (folder / "schema").mkdir(parents=True, exist_ok=True)
    (folder / "schema" / "lab3emg.json").write_text(json.dumps(SCHEMA))
    (folder / "lab3.json").write_text(json.dumps({**FORMAT, **changes}))
    return folder / "lab3.json"


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> tuple[Path, Path]:
    """Two people, two trials each (one of NP02's with a disconnected EMG2), a stray file, a format."""
    root = tmp_path_factory.mktemp("lab")
    for name, phase in (("walkNorm_NP01a01", 0.0), ("walkNorm_NP01a02", 0.3), ("walkNorm_NP02a01", 0.6)):
        write_c3d(root / "data" / f"{name}.c3d", phase=phase)
    write_c3d(root / "data" / "walkNorm_NP02a02.c3d", phase=0.9, dead=1)
    write_c3d(root / "data" / "static_NP01.c3d", seconds=2, phase=0.1)
    return root / "data", write_format(root / "formats")


def test_the_files_load_on_the_schema_clock_with_units_signs_and_people(lab):
    data, fmt = lab
    trials, skipped = scan_c3d(sorted(data.glob("*.c3d")), fmt)
    assert [t.name for t in trials] == ["walkNorm_NP01a01", "walkNorm_NP01a02", "walkNorm_NP02a01"]
    assert [t.subject for t in trials] == ["NP01", "NP01", "NP02"] and all(t.sample_rate_hz == CLOCK_HZ for t in trials)
    reasons = {s.path.name: s.reason for s in skipped}
    assert "does not match the format's subject regex" in reasons["static_NP01.c3d"]
    assert re.match(r"EMG not connected: EMG2.v \(std 0.000\d+ mV\) < 0.05 x the set's", reasons["walkNorm_NP02a02.c3d"])
    trial = trials[0]
    assert len(trial) == (8 * POINT_HZ - 1) * CLOCK_HZ // POINT_HZ + 1  # up to the knee's last sample, no later
    assert 0.02 < trial.channel("emg1").std() < 0.2  # ~100 uV raw EMG in volts, now in mV
    assert trial.target.mean() > 20  # stored flexion-negative, now positive


def test_a_lab_s_c3d_files_train_and_evaluate_through_the_cli_with_only_a_format(lab, tmp_path):
    data, fmt = lab
    result = subprocess.run([sys.executable, "-m", "kneecast", "train", "--data", str(data), "--format", str(fmt),
                             "--protocol", "loso", "--subject", "NP02", "--seq-len", "64", "--label-len", "32",
                             "--pred-len", "20", "--epochs", "1", "--max-train-windows", "64", "--max-val-windows", "64",
                             "--emg-envelope", "--out", str(tmp_path / "lab.pt")],  # with the progress lines: on stderr
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout)  # stdout is the JSON alone
    assert "epoch 1: train" in result.stderr and out["arch"] == "focalgatednet-anchored-slope"
    assert set(out["validation_mae_at_step_h"]) == set(out["test_mae_at_step_h"]) == {"model", "persistence", "constant-velocity"}
    assert out["data"]["trials_per_split"]["test"] == ["walkNorm_NP02a01"] and {"cpu", "commit", "command"} <= set(out["provenance"])
    assert all(np.isfinite(v["mae"]) for v in out["test_at_step_h"].values())
    assert "walkNorm_NP02a02" in result.stderr  # the skipped file is said


def test_a_slower_signal_is_held_and_no_tick_sees_a_later_sample():
    knee = np.cumsum(np.random.default_rng(0).standard_normal(300))
    held = on_clock(knee, POINT_HZ, CLOCK_HZ, 1994)
    newest = np.floor(np.arange(1994) / CLOCK_HZ * POINT_HZ + 1e-9).astype(int)
    np.testing.assert_array_equal(held, knee[newest])
    stepped = knee.copy()
    stepped[120:] += 20.0  # sample 120 is at 0.8 s: ticks before 800 must not move
    moved = np.flatnonzero(on_clock(stepped, POINT_HZ, CLOCK_HZ, 1994) != held)
    assert moved[0] == 800


def test_a_faster_signal_is_low_passed_causally_before_it_is_held():
    """50 Hz passes (delayed by the filter's half length), 700 Hz (above the 1 kHz clock's 500 Hz
    Nyquist frequency, which would fold to 300 Hz) is removed, and an impulse moves no earlier tick."""
    t = np.arange(3 * ANALOG_HZ) / ANALOG_HZ
    ticks = 2999
    clock_t = np.arange(ticks) / CLOCK_HZ
    slow = on_clock(np.sin(2 * np.pi * 50 * t), ANALOG_HZ, CLOCK_HZ, ticks)
    taps = 2 * round(4 * ANALOG_HZ / CLOCK_HZ) + 1
    delay_s = (taps - 1) / 2 / ANALOG_HZ
    later = clock_t > 0.1
    assert np.abs(slow[later] - np.sin(2 * np.pi * 50 * (clock_t[later] - delay_s))).max() < 0.2  # held, delayed
    fast = on_clock(np.sin(2 * np.pi * 700 * t), ANALOG_HZ, CLOCK_HZ, ticks)
    assert np.abs(fast[later]).std() < 0.1 * np.sin(2 * np.pi * 700 * t).std()
    impulse = np.zeros_like(t)
    impulse[1500] = 1.0  # at 1.0 s
    assert np.flatnonzero(on_clock(impulse, ANALOG_HZ, CLOCK_HZ, ticks))[0] == 1000
    assert ANTIALIAS_CUTOFF < 0.5


def test_units_from_the_file_are_converted_and_the_rule_works_in_any_unit(tmp_path):
    fmt = C3DFormat.load(write_format(tmp_path / "f"))
    volts = load_c3d([write_c3d(tmp_path / "v" / "walkNorm_NP01a01.c3d")], fmt)[0]
    micro = load_c3d([write_c3d(tmp_path / "u" / "walkNorm_NP01a01.c3d", emg_volts=100.0, units="uV")], fmt)[0]
    np.testing.assert_allclose(micro.channel("emg1"), volts.channel("emg1"), rtol=1e-5, atol=1e-7)  # 100 uV = 1e-4 V
    absolute = replace(fmt, disconnected={"rule": "absolute", "min_std": 5.0})  # biomechZoo's 5 mV on this lab's 0.1 mV
    with pytest.warns(UserWarning), pytest.raises(ValueError, match=r"EMG not connected: EMG1.v \(std 0.0\d+ mV\).* < 5 mV std"):
        load_c3d([tmp_path / "v" / "walkNorm_NP01a01.c3d"], absolute)


def test_bad_input_is_a_clear_error_naming_the_file_and_the_label(lab, tmp_path):
    data, _ = lab
    one = [data / "walkNorm_NP01a01.c3d"]
    missing = write_format(tmp_path / "m", channels={**FORMAT["channels"], "emg3": {"analog": "EMG 3"}})
    with pytest.raises(ValueError, match=r"walkNorm_NP01a01.c3d: channel 'emg3' needs analog label 'EMG 3', which the file "
                                         r"lacks; its analog labels: \['EMG1.v', 'EMG2.v', 'EMG3.v', 'Force.Fz'\]"):
        load_c3d(one, missing)
    force = write_format(tmp_path / "n", channels={**FORMAT["channels"], "emg3": {"analog": "Force.Fz"}})
    with pytest.raises(ValueError, match=r"walkNorm_NP01a01.c3d: channel 'emg3' \(N in the file\): unit 'N' cannot be "
                                         r"converted to the schema's 'mV'"):
        load_c3d(one, force)
    nobody = write_format(tmp_path / "r", subject="^walk_(?P<subject>S\\d+)$")
    with pytest.raises(ValueError, match=r"subject rule \"\^walk_\(\?P<subject>S\\d\+\)\$\" matches none of the 1 file"):
        load_c3d(one, nobody)
    typo = write_format(tmp_path / "t", side=["L"])
    with pytest.raises(ValueError, match=r"t/lab3.json: unknown format keys \['side'\] \(known: .*'sides'"):
        load_c3d(one, typo)
    bad_source = write_format(tmp_path / "s", channels={**FORMAT["channels"], "emg1": {"analogue": "EMG1.v"}})
    with pytest.raises(ValueError, match=r"s/lab3.json: channel 'emg1': give exactly one of \"analog\" or \"point\""):
        C3DFormat.load(bad_source)
    no_sides = write_format(tmp_path / "d", channels={**FORMAT["channels"], "emg1": {"analog": "{side} EMG1"}})
    with pytest.raises(ValueError, match=r"label '\{side\} EMG1' holds \{side\} but the format gives no \"sides\""):
        C3DFormat.load(no_sides)
    result = subprocess.run([sys.executable, "-m", "kneecast", "train", "--data", str(data), "--format", str(missing),
                             "--epochs", "1", "--out", str(tmp_path / "x.pt")], capture_output=True, text=True, timeout=300)
    assert result.returncode != 0 and "Traceback" not in result.stderr and "needs analog label 'EMG 3'" in result.stderr


def test_data_inspect_lists_labels_rates_units_levels_and_writes_a_skeleton_that_loads(lab, tmp_path):
    data, _ = lab
    result = subprocess.run([sys.executable, "-m", "kneecast", "data", "inspect", str(data), "--out", str(tmp_path / "mine.json")],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert any(line.startswith(f"{data / 'walkNorm_NP01a01.c3d'}: c3d, 8.00 s") for line in lines)
    row = next(line for line in lines if "'EMG1.v'" in line)
    assert "1500 Hz" in row and " V " in row
    assert any("'RKneeAngles'" in line and "150 Hz" in line and "deg" in line for line in lines)
    dead = [line for line in lines if "'EMG2.v'" in line]
    assert sum("not connected?" in line for line in dead) == 1  # only walkNorm_NP02a02's
    fmt = json.loads((tmp_path / "mine.json").read_text())
    assert fmt["format"] == "c3d" and fmt["schema"] == "mine.schema.json" and "To do" in fmt["description"]
    assert fmt["channels"]["knee_sagittal"] == {"point": "RKneeAngles", "component": "x"}
    assert {fmt["channels"][n]["analog"] for n in fmt["channels"] if n != "knee_sagittal"} == {"EMG1.v", "EMG2.v", "EMG3.v"}
    schema = json.loads((tmp_path / "mine.schema.json").read_text())
    assert schema["sample_rate_hz"] == ANALOG_HZ and {c["group"] for c in schema["channels"]} == {"emg", "gon"}
    trials = load_c3d(sorted(data.glob("walkNorm_*.c3d")), tmp_path / "mine.json")  # as written, it reads the files
    assert len(trials) == 3 and trials[0].sample_rate_hz == ANALOG_HZ and trials[0].schema.names[-1] == "knee_sagittal"


def test_data_inspect_reads_delimited_text_and_sees_a_held_column(tmp_path):
    t = np.arange(3000) / 1000
    knee = 30 + 20 * np.sin(2 * np.pi * t)
    knee_held = knee[(np.arange(3000) // 20) * 20]  # stored at 1 kHz from 50 Hz samples
    emg = np.random.default_rng(0).standard_normal(3000) * 0.05
    rows = "\n".join(f"{a:.3f};{e:.5f};{k:.4f}" for a, e, k in zip(t, emg, knee_held))
    (tmp_path / "walk.csv").write_text("recorded 2026-01-01\ntime;VL;KneeAngle\n" + rows + "\n")
    result = subprocess.run([sys.executable, "-m", "kneecast", "data", "inspect", str(tmp_path / "walk.csv"), "--out",
                             str(tmp_path / "f.json")], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "3000 rows, delimiter semicolon, 2 header line(s)" in result.stdout
    assert "repeats each value ~20 rows" in next(line for line in result.stdout.splitlines() if "KneeAngle" in line)
    fmt = json.loads((tmp_path / "f.json").read_text())
    assert fmt | {"description": ""} == {
        "description": "", "format": "text", "schema": "f.schema.json", "knee_flexion": "positive", "delimiter": ";",
        "header_lines": 2, "names_line": 1, "sample_rate_hz": 1000.0, "original_rates_hz": {"knee_sagittal": 50.0},
        "channels": {"vl": "VL", "knee_sagittal": "KneeAngle"}}
    trial = load_trials(DataConfig(data=(str(tmp_path / "walk.csv"),), format=str(tmp_path / "f.json")))[0]
    np.testing.assert_allclose(trial.target, knee_held, atol=1e-3)  # read at its true 50 Hz samples, held
    bad = subprocess.run([sys.executable, "-m", "kneecast", "data", "inspect", str(tmp_path / "nothing")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "nothing: no such file or directory" in bad.stderr and "Traceback" not in bad.stderr
