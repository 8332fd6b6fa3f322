"""The Camargo loader on hand-built trees: alignment, both file forms, cache, and clear errors."""

import os

import numpy as np
import pandas as pd
import pytest

from kneecast.gait.camargo import load_camargo
from kneecast.gait.schema import paper_schema
from kneecast.gait.synth import COLUMNS

SCHEMA = paper_schema()
T0 = 512.25  # absolute start time, as in the release


def _tables(seconds=1.0, imu_offset=0.002):
    """emg/gon at 1 kHz and imu at 200 Hz; every IMU column a distinct linear function of time."""
    t = T0 + np.arange(int(seconds * 1000)) / 1000.0
    ti = T0 + imu_offset + np.arange(int(seconds * 200)) / 200.0
    rng = np.random.default_rng(0)
    tables = {
        "emg": pd.DataFrame({"Header": t, **{c: rng.normal(0, 0.1, len(t)) for c in COLUMNS["emg"]}}),
        "gon": pd.DataFrame({"Header": t, **{c: 20 + 10 * np.sin(t + i) for i, c in enumerate(COLUMNS["gon"])}}),
        "imu": pd.DataFrame({"Header": ti, **{c: (i + 1) * (ti - T0) - i for i, c in enumerate(COLUMNS["imu"])}}),
    }
    return tables


def _write(root, tables, trial="levelground_ccw_normal_01_01", subject="AB06", mode="levelground", ext=".csv"):
    for sensor, df in tables.items():
        folder = root / subject / "10_09_18" / mode / sensor
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{trial}{ext}"
        if ext == ".csv":
            df.to_csv(path, index=False, float_format="%.9f")
        else:
            import matio

            matio.save_to_mat(str(path), {"data": df}, version="v7")
    return root / subject / "10_09_18" / mode


def test_the_imu_is_held_onto_the_emg_clock_and_the_trial_is_cropped(tmp_path):
    tables = _tables()
    _write(tmp_path, tables)
    (trial,) = load_camargo(tmp_path)
    t = tables["emg"]["Header"].to_numpy()
    imu_t = tables["imu"]["Header"].to_numpy()
    clock = t[(t >= imu_t[0]) & (t <= imu_t[-1])]  # cropped to the span every sensor covers
    assert trial.data.shape == (len(clock), 40)
    newest = np.searchsorted(imu_t, clock + 1e-9, side="right") - 1  # the newest IMU sample at or before each frame
    for i, name in enumerate(COLUMNS["imu"]):
        np.testing.assert_allclose(trial.channel(name), (i + 1) * (imu_t[newest] - T0) - i, atol=1e-5)
    start = np.searchsorted(t, clock[0])
    np.testing.assert_allclose(trial.channel("knee_sagittal"), tables["gon"]["knee_sagittal"][start:start + len(clock)], atol=1e-5)
    assert (trial.subject, trial.mode, trial.name) == ("AB06", "levelground", "levelground_ccw_normal_01_01")


def test_an_imu_step_after_a_frame_moves_no_frame_at_or_before_it(tmp_path):
    tables = _tables()
    _write(tmp_path / "a", tables)
    step_at = T0 + 0.4013  # between two IMU samples
    stepped = {k: v.copy() for k, v in tables.items()}
    later = stepped["imu"]["Header"] > step_at
    stepped["imu"].loc[later, COLUMNS["imu"]] += 50.0
    _write(tmp_path / "b", stepped)
    (before,), (after,) = load_camargo(tmp_path / "a"), load_camargo(tmp_path / "b")
    clock = tables["emg"]["Header"].to_numpy()
    clock = clock[(clock >= tables["imu"]["Header"].iloc[0])][: len(before)]
    at_or_before = clock <= step_at
    np.testing.assert_array_equal(before.data[at_or_before], after.data[at_or_before])
    assert not np.array_equal(before.data[~at_or_before], after.data[~at_or_before])


def test_mat_table_round_trip_matches_csv(tmp_path):
    tables = _tables(0.5)
    _write(tmp_path / "csv", tables)
    _write(tmp_path / "mat", tables, ext=".mat")
    (from_csv,), (from_mat,) = load_camargo(tmp_path / "csv"), load_camargo(tmp_path / "mat")
    np.testing.assert_allclose(from_mat.data, from_csv.data, atol=1e-6)
    assert from_mat.name == from_csv.name


def test_trial_names_and_folders_match_case_insensitively_and_filters_apply(tmp_path):
    tables = _tables(0.3)
    mode_dir = _write(tmp_path, tables, trial="Ramp_3_r_01_01", mode="ramp")
    (mode_dir / "imu" / "Ramp_3_r_01_01.csv").rename(mode_dir / "imu" / "ramp_3_R_01_01.csv")
    _write(tmp_path, tables, subject="AB07")
    assert [t.name for t in load_camargo(tmp_path, subjects=["ab06"])] == ["Ramp_3_r_01_01"]
    assert {t.subject for t in load_camargo(tmp_path, modes=["LevelGround"])} == {"AB07"}
    with pytest.raises(FileNotFoundError, match="AB99"):
        load_camargo(tmp_path, subjects=["AB99"])


def test_knee_sign_convention_is_converted_when_stated(tmp_path):
    _write(tmp_path, _tables(0.3))
    (positive,), (negative,) = load_camargo(tmp_path), load_camargo(tmp_path, knee_flexion="negative")
    np.testing.assert_array_equal(negative.target, -positive.target)
    np.testing.assert_array_equal(negative.channel("hip_sagittal"), positive.channel("hip_sagittal"))
    with pytest.raises(ValueError, match="knee_flexion"):
        load_camargo(tmp_path, knee_flexion="flexion-down")


def test_cache_is_used_then_invalidated_when_a_source_changes(tmp_path):
    tables = _tables(0.3)
    mode_dir = _write(tmp_path / "data", tables)
    cache = tmp_path / "cache"
    (first,) = load_camargo(tmp_path / "data", cache_dir=cache)
    assert len(list(cache.glob("*.npy"))) == 1
    (again,) = load_camargo(tmp_path / "data", cache_dir=cache)
    np.testing.assert_array_equal(first.data, again.data)
    tables["gon"]["knee_sagittal"] += 5.0
    _write(tmp_path / "data", tables)
    gon = mode_dir / "gon" / "levelground_ccw_normal_01_01.csv"
    os.utime(gon, ns=(gon.stat().st_atime_ns, gon.stat().st_mtime_ns + 10**9))
    (changed,) = load_camargo(tmp_path / "data", cache_dir=cache)
    np.testing.assert_allclose(changed.target, first.target + 5.0, atol=1e-4)
    assert len(list(cache.glob("*.npy"))) == 2


def test_missing_sensor_folder_is_a_clear_error(tmp_path):
    tables = _tables(0.3)
    del tables["imu"]
    _write(tmp_path, tables)
    with pytest.raises(FileNotFoundError, match=r"levelground: missing sensor folder 'imu'"):
        load_camargo(tmp_path)


def test_folders_without_any_sensor_folder_are_not_modes(tmp_path):
    _write(tmp_path, _tables(0.3))
    (tmp_path / "AB06" / "10_09_18" / "osimxml" / "scaled").mkdir(parents=True)
    assert [t.mode for t in load_camargo(tmp_path)] == ["levelground"]


def test_missing_trial_file_names_the_folder_and_trial(tmp_path):
    mode_dir = _write(tmp_path, _tables(0.3))
    (mode_dir / "gon" / "levelground_ccw_normal_01_01.csv").unlink()
    with pytest.raises(FileNotFoundError, match=r"gon: missing file for trial 'levelground_ccw_normal_01_01'"):
        load_camargo(tmp_path)


def test_missing_column_names_the_file_and_column(tmp_path):
    tables = _tables(0.3)
    tables["imu"] = tables["imu"].drop(columns=["thigh_Gyro_Y"])
    _write(tmp_path, tables)
    with pytest.raises(ValueError, match=r"imu[/\\]levelground_ccw_normal_01_01\.csv: missing column 'thigh_Gyro_Y'"):
        load_camargo(tmp_path)


def test_missing_header_column_is_a_clear_error(tmp_path):
    tables = _tables(0.3)
    tables["emg"] = tables["emg"].rename(columns={"Header": "Time"})
    _write(tmp_path, tables)
    with pytest.raises(ValueError, match=r"emg[/\\].*\.csv: missing time column 'Header'"):
        load_camargo(tmp_path)


def test_non_monotonic_header_names_the_file_and_row(tmp_path):
    tables = _tables(0.3)
    tables["gon"].loc[100, "Header"] = tables["gon"].loc[98, "Header"]
    _write(tmp_path, tables)
    with pytest.raises(ValueError, match=r"gon[/\\].*\.csv: Header is not strictly increasing at row 100"):
        load_camargo(tmp_path)


def test_nan_run_names_the_file_column_and_rows(tmp_path):
    tables = _tables(0.3)
    tables["emg"].loc[40:59, "soleus"] = np.nan
    _write(tmp_path, tables)
    with pytest.raises(ValueError, match=r"emg[/\\].*\.csv: column 'soleus' has a NaN run at rows 40\.\.59 \(20 NaN"):
        load_camargo(tmp_path)


def test_empty_or_missing_root_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such data directory"):
        load_camargo(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no Camargo trials found"):
        load_camargo(tmp_path)
