"""Generic delimited-text recordings: the real UCI file, user formats, and clear errors."""

import json

import numpy as np
import pytest

from kneecast.gait.generic import TextFormat, load_text, load_uci_lowerlimb
from kneecast.gait.schema import ChannelSchema
from tests.common import UCI


SCHEMA2 = {
    "name": "two",
    "sample_rate_hz": 1000,
    "target": {"channel": "knee_sagittal", "knee_flexion": "positive"},
    "channels": [
        {"name": "vastuslateralis", "group": "emg", "unit": "mV", "rate_hz": 1000},
        {"name": "knee_sagittal", "group": "gon", "unit": "deg", "rate_hz": 500},
    ],
}


@pytest.mark.skipif(not UCI.exists(), reason="real data ../shared/data/real/ not present")
def test_real_uci_recording_loads_with_channels_identified_and_ragged_rows_counted(caplog):
    with caplog.at_level("WARNING"):
        trial = load_uci_lowerlimb(UCI)
    assert trial.schema.names == ["rectusfemoris", "bicepsfemoris", "vastusmedialis", "semitendinosus", "knee_sagittal"]
    assert trial.schema.target == "knee_sagittal" and trial.sample_rate_hz == 1000.0
    assert trial.data.shape == (5681, 5)  # the header says 5681 EMG values
    assert trial.notes["dropped_rows"] == 20  # 19 knee-only rows and one empty row at the end
    assert "dropped 20 incomplete trailing rows" in caplog.text
    assert trial.target[0] == pytest.approx(57.6) and 0.0 < trial.target.min() and trial.target.max() < 90.0
    # the knee is read at its true 50 Hz (every 20th row, the logger's up-sampling left out) and held
    rows = np.loadtxt(UCI.read_text().splitlines()[7:7 + 5681], delimiter="\t")
    np.testing.assert_allclose(trial.target, rows[(np.arange(5681) // 20) * 20, 4], atol=1e-5)
    emg = trial.data[:, :4]
    assert np.abs(emg.mean(0)).max() < 0.01 and (emg.std(0) > 1e-3).all()  # zero-mean raw EMG, all live


def _user_files(tmp_path, rows, knee_flexion="negative"):
    (tmp_path / "two.json").write_text(json.dumps(SCHEMA2))
    fmt = {
        "schema": str(tmp_path / "two.json"),
        "delimiter": ";",
        "header_lines": 2,
        "names_line": 1,
        "time_column": "t_ms",
        "time_scale_s": 0.001,
        "channels": {"vastuslateralis": "VL", "knee_sagittal": "Knee"},
        "knee_flexion": knee_flexion,
    }
    (tmp_path / "fmt.json").write_text(json.dumps(fmt))
    path = tmp_path / "rec.txt"
    path.write_text("exported by someone's logger\nt_ms;Knee;VL\n" + "\n".join(rows) + "\n")
    return path, tmp_path / "fmt.json"


def test_user_format_with_time_column_resamples_and_flips_a_negative_knee(tmp_path):
    rows = [f"{2 * i};{-0.5 * i};{0.01 * (-1) ** i}" for i in range(50)]  # 500 Hz, knee flexion negative
    path, fmt = _user_files(tmp_path, rows + ["100;-25.0"])
    trial = load_text(path, fmt)
    assert trial.data.shape == (99, 2)  # 0..98 ms at 1 kHz
    np.testing.assert_allclose(trial.target, 0.5 * (np.arange(99) // 2), atol=1e-5)  # held; flexion now positive
    assert trial.notes["dropped_rows"] == 1


@pytest.mark.skipif(not UCI.exists(), reason="real data ../shared/data/real/ not present")
def test_a_knee_step_after_a_row_moves_no_frame_at_or_before_it(tmp_path):
    lines = UCI.read_text().splitlines()
    step_row = 1001  # data row; the knee's next true sample is row 1020
    for i in range(7 + step_row, len(lines)):
        fields = lines[i].split("\t")
        if len(fields) >= 5 and fields[4].strip():
            fields[4] = f"{float(fields[4]) + 20.0:.1f}"
            lines[i] = "\t".join(fields)
    stepped = tmp_path / UCI.name
    stepped.write_text("\n".join(lines) + "\n")
    before, after = load_uci_lowerlimb(UCI), load_uci_lowerlimb(stepped)
    np.testing.assert_array_equal(before.data[:step_row], after.data[:step_row])
    np.testing.assert_allclose(after.target[1020:] - before.target[1020:], 20.0, atol=1e-4)


def test_a_step_in_a_slower_file_moves_no_frame_before_it(tmp_path):
    """A 500 Hz file onto the 1 kHz clock: a step from row k on (k x 2 ms) leaves every frame before it alone."""
    rows = [f"{2 * i};{-0.5 * i};{0.01 * (-1) ** i}" for i in range(50)]
    path, fmt = _user_files(tmp_path, rows)
    stepped_rows = [f"{2 * i};{-0.5 * i - 30.0 * (i >= 20)};{0.01 * (-1) ** i + (i >= 20)}" for i in range(50)]
    (tmp_path / "b").mkdir()
    stepped, _ = _user_files(tmp_path / "b", stepped_rows)
    before, after = load_text(path, fmt), load_text(stepped, fmt)
    np.testing.assert_array_equal(before.data[:40], after.data[:40])
    assert (before.data[40:] != after.data[40:]).all()


def test_ragged_row_inside_the_data_is_an_error_naming_the_line(tmp_path):
    rows = [f"{2 * i};{i};0.0" for i in range(10)]
    rows[4] = "8;4"
    path, fmt = _user_files(tmp_path, rows)
    with pytest.raises(ValueError, match=r"rec\.txt: line 7 has not 3 values"):
        load_text(path, fmt)


def test_user_format_errors_are_specific(tmp_path):
    rows = [f"{2 * i};{i};0.0" for i in range(10)]
    path, fmt = _user_files(tmp_path, rows)
    config = json.loads(fmt.read_text())
    with pytest.raises(ValueError, match=r"rec\.txt: missing column 'VM'"):
        load_text(path, TextFormat(**{**config, "channels": {"vastuslateralis": "VM", "knee_sagittal": "Knee"}}))
    with pytest.raises(ValueError, match=r"channels \['vastuslateralis'\] are not mapped"):
        load_text(path, TextFormat(**{**config, "channels": {"knee_sagittal": "Knee"}}))
    with pytest.raises(TypeError, match="knee_flexion"):  # the sign is stated, never defaulted
        TextFormat(**{k: v for k, v in config.items() if k != "knee_flexion"})
    with pytest.raises(ValueError, match="exactly one of time_column or sample_rate_hz"):
        TextFormat(**{**config, "sample_rate_hz": 1000.0})
    fmt.write_text(json.dumps({**config, "knee_sign": "positive"}))
    with pytest.raises(ValueError, match=r"unknown format keys \['knee_sign'\]"):
        TextFormat.load(fmt)


def test_non_monotonic_time_and_nan_runs_are_named(tmp_path):
    rows = [f"{2 * i};{i};0.0" for i in range(10)]
    rows[6] = "4;6;0.0"
    path, fmt = _user_files(tmp_path, rows)
    with pytest.raises(ValueError, match=r"rec\.txt: 't_ms' is not strictly increasing at row 6"):
        load_text(path, fmt)
    rows = [f"{2 * i};{'nan' if 3 <= i < 6 else i};0.0" for i in range(10)]
    path, fmt = _user_files(tmp_path, rows)
    with pytest.raises(ValueError, match=r"rec\.txt: column 'knee_sagittal' has a NaN run at rows 3\.\.5"):
        load_text(path, fmt)


def test_bundled_uci_schema_is_a_valid_schema():
    schema = ChannelSchema.load("uci4emg")
    assert schema.knee_flexion == "positive" and [c.group for c in schema.channels] == ["emg"] * 4 + ["gon"]


CAMARGO_SWINGS = UCI.with_name("camargo_AB16_levelground_ccw_normal_gaitSignals.mat")


@pytest.mark.skipif(not CAMARGO_SWINGS.exists(), reason="real data ../shared/data/real/ not present")
def test_real_camargo_swing_segments_load_flexion_positive():
    from kneecast.gait.camargo import load_gait_signals

    swings = load_gait_signals(CAMARGO_SWINGS)
    assert len(swings) == 63 and sum(len(s) for s in swings) == 4840  # PROVENANCE: 63 segments, 4840 samples
    assert all(s.subject == "AB16" and s.sample_rate_hz == 200.0 and 50 < len(s) < 100 for s in swings)
    peaks = np.array([s.target.max() for s in swings])
    assert 50.0 < np.median(peaks) < 80.0  # swing flexion peak, now positive (IK stores it negative)
    assert all(np.abs(np.diff(s.target)).max() < 20.0 for s in swings)  # cut exactly at the joins


def test_relative_schema_path_in_a_format_resolves_against_the_format_file(tmp_path, monkeypatch):
    rows = [f"{2 * i};{-i};0.0" for i in range(10)]
    path, fmt = _user_files(tmp_path, rows)
    config = json.loads(fmt.read_text())
    fmt.write_text(json.dumps({**config, "schema": "two.json"}))  # beside the format, not the current directory
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert TextFormat.load(fmt).schema == str(tmp_path / "two.json")
    assert load_text(path, fmt).schema.name == "two"
    assert TextFormat.load(fmt, knee_flexion="positive").knee_flexion == "positive"  # a command-line override
    fmt.write_text(json.dumps({**config, "schema": "missing.json"}))
    with pytest.raises(ValueError, match=r"missing\.json: no such schema file \(bundled schemas: .*paper40.*\)"):
        load_text(path, fmt)
