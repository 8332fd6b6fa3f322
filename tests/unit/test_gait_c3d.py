"""The C3D loader with the bundled biomechzoo format on the real biomechZoo files: channel mapping, one
clock, disconnected-EMG detection checked against the recording's own channel summary, subjects, and
clear errors. tests/system/test_gait_c3d_formats.py covers other labs' files (written here)."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from dataclasses import replace

from kneecast.gait.c3d import C3DFormat, load_c3d, scan_c3d
from kneecast.gait.schema import ChannelSchema
from tests.common import BIOMECHZOO

pytest.importorskip("ezc3d")
pytestmark = pytest.mark.skipif(not BIOMECHZOO.exists(), reason="real data ../shared/data/real/biomechzoo not present")
SCHEMA = ChannelSchema.load("biomechzoo4emg")
FORMAT = C3DFormat.load("biomechzoo")
EMG_LABELS = [FORMAT.channels[c.name]["analog"] for c in SCHEMA.by_group("emg")]
CONNECTED_STD_MV = FORMAT.disconnected["min_std"]


def summary() -> dict[str, set[str]]:
    """channel_summary.txt: file -> the EMG labels its authors found connected (std > 5 mV)."""
    lines = (BIOMECHZOO / "channel_summary.txt").read_text().splitlines()[1:]
    return {f: set(filter(None, cols.split(","))) for f, *_, cols in (line.split("\t") for line in lines)}


@pytest.fixture(scope="module")
def scanned():
    return scan_c3d(sorted(BIOMECHZOO.glob("*.c3d")), FORMAT)


def test_detection_agrees_with_the_channel_summary(scanned):
    trials, skipped = scanned
    connected = summary()
    kept = {(t.notes["file"], t.notes["side"]) for t in trials}
    walking = [p for p in sorted(BIOMECHZOO.glob("*.c3d")) if p.name.startswith(("Straight_", "Turn_"))]
    assert len(walking) == 33
    for path in walking:
        for side in "LR":
            needed = {label.format(side=side) for label in EMG_LABELS}
            assert ((path.name, side) in kept) == (needed <= connected[path.name]), (path.name, side)
    for s in skipped:
        if s.side:  # the reason names exactly the channels the summary lacks
            missing = {label.format(side=s.side) for label in EMG_LABELS} - connected[s.path.name]
            named = {part.split(" (std")[0] for part in s.reason.split(": ", 1)[1].split(" < ")[0].split(", ")}
            assert named == missing, s
    assert all(s.side is None and "does not match the format's subject regex" in s.reason
               for s in skipped if s.path.name.startswith("Static_"))


def test_the_relative_rule_finds_the_same_electrodes_without_knowing_the_unit(scanned):
    """The default rule (a level far below the set's own) needs no threshold in volts: on this set it
    keeps every leg the authors' 5 mV rule keeps, plus one whose tibialis anterior reads 4.7 mV."""
    kept = {t.name for t in scanned[0]}
    relative = replace(FORMAT, disconnected={"rule": "relative", "ratio": 0.05})
    assert {t.name for t in scan_c3d(sorted(BIOMECHZOO.glob("*.c3d")), relative)[0]} - kept == {"Turn_HC030A22_R"}
    assert {t.name for t in scan_c3d(sorted(BIOMECHZOO.glob("*.c3d")), replace(relative, disconnected={"rule": "relative", "ratio": 0.1}))[0]} == kept


def test_trials_on_the_emg_clock_with_the_knee_held(scanned):
    import ezc3d

    trials, _ = scanned
    assert len(trials) == 33 and len({t.subject for t in trials}) == 13
    assert not any(t.name.startswith("Static_") for t in trials)
    trial = next(t for t in trials if t.name == "Straight_HC003B08_R")
    assert trial.subject == "HC003" and trial.mode == "straight" and trial.sample_rate_hz == 1000
    assert trial.schema.names == SCHEMA.names and trial.data.dtype == np.float32
    raw = ezc3d.c3d(str(BIOMECHZOO / "Straight_HC003B08.c3d"))
    labels = [s.strip() for s in raw["parameters"]["POINT"]["LABELS"]["value"]]
    knee_100hz = raw["data"]["points"][0, labels.index("RKneeAngles")]
    assert len(trial) == (len(knee_100hz) - 1) * 10 + 1  # up to the last knee sample, no extrapolation
    np.testing.assert_allclose(trial.target[::10], knee_100hz, atol=1e-4)  # point frames land on the samples
    for k in range(1, 10):  # between two point frames, the newer one at or before: sample-and-hold, causal
        np.testing.assert_allclose(trial.target[k::10], knee_100hz[:-1], atol=1e-4)
    assert 50 < trial.target.max() < 70 and trial.target.min() < 10  # flexion positive, a walking knee
    analog_labels = [s.strip() for s in raw["parameters"]["ANALOG"]["LABELS"]["value"]]
    rect_volts = raw["data"]["analogs"][0, analog_labels.index("R Rect"), : len(trial)]
    np.testing.assert_allclose(trial.channel("rectusfemoris"), rect_volts * 1000, rtol=1e-5, atol=1e-4)  # mV
    assert all(t.data[:, :4].std(axis=0).min() > CONNECTED_STD_MV for t in trials)


def test_load_warns_about_skips_and_subjects_come_from_names():
    files = [BIOMECHZOO / "Straight_HC040A14.c3d", BIOMECHZOO / "Turn_HC002D25.c3d", BIOMECHZOO / "Static_HC030A01.c3d"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trials = load_c3d(files, "biomechzoo")
    assert [t.name for t in trials] == ["Turn_HC002D25_R"] and trials[0].subject == "HC002" and trials[0].mode == "turn"
    text = str(caught[0].message)
    assert "Straight_HC040A14.c3d/L: EMG not connected: L Rect" in text
    assert "Static_HC030A01.c3d: file name does not match the format's subject regex" in text
    with pytest.warns(UserWarning, match="skipped"), pytest.raises(ValueError, match="no usable trial in 1 C3D file"):
        load_c3d([BIOMECHZOO / "Straight_HC040A14.c3d"], "biomechzoo")
    with pytest.raises(ValueError, match=r"subject rule .* matches none of the 1 file\(s\) \(e.g. 'Static_HC030A01'\)"):
        load_c3d([BIOMECHZOO / "Static_HC030A01.c3d"], "biomechzoo")


def test_schema_channel_the_format_does_not_map_is_named():
    with pytest.raises(ValueError, match=r"schema 'uci4emg' channels \['bicepsfemoris', 'vastusmedialis', 'semitendinosus'\] "
                                         r"are not mapped to C3D labels"):
        load_c3d([BIOMECHZOO / "Turn_HC002D25.c3d"], "biomechzoo", schema="uci4emg")


def knee_step(source: Path, out: Path, from_frame: int, deg: float = 20.0) -> Path:
    """A copy of a C3D file whose right knee angle is raised by `deg` from point frame `from_frame` on."""
    import ezc3d

    c3d = ezc3d.c3d(str(source))
    labels = [s.strip() for s in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    points = c3d["data"]["points"]
    points[0, labels.index("RKneeAngles"), from_frame:] += deg
    c3d["data"]["points"] = points
    out.mkdir(parents=True, exist_ok=True)
    c3d.write(str(out / source.name))
    return out / source.name


def test_a_knee_step_from_a_point_frame_on_moves_no_earlier_frame(tmp_path):
    """Raise the knee by 20 deg from point frame 200 on, write the file, read it again: every model-clock
    frame before 200 x 10 is unchanged (an interpolated knee moved the 9 frames before it by up to 18 deg)."""
    source = BIOMECHZOO / "Straight_HC003B08.c3d"
    stepped = knee_step(source, tmp_path, 200)
    schema = ChannelSchema.load("biomechzoo4emg")
    before, after = (next(t for t in scan_c3d([p], FORMAT, schema)[0] if t.notes["side"] == "R") for p in (source, stepped))
    frame = 200 * 10  # point frame 200 on the 1 kHz analog clock
    np.testing.assert_array_equal(before.target[:frame], after.target[:frame])
    np.testing.assert_allclose(after.target[frame:] - before.target[frame:], 20.0, atol=1e-3)


def test_data_align_writes_what_the_model_sees_and_no_row_before_a_step_moves(tmp_path):
    """`kneecast data align`: one CSV per trial, time_s + the schema's channels; a knee step from point
    frame 150 on leaves every row before 1.5 s as it was."""
    import subprocess
    import sys

    source = BIOMECHZOO / "Straight_HC003B08.c3d"
    stepped = knee_step(source, tmp_path / "stepped", 150)
    for name, path in (("a", source), ("b", stepped)):
        result = subprocess.run([sys.executable, "-m", "kneecast", "data", "align", str(path), "--format", "biomechzoo",
                                 "--out", str(tmp_path / name)],
                                capture_output=True, text=True, timeout=300)
        assert result.returncode == 0, result.stderr
    before = np.loadtxt(tmp_path / "a" / "Straight_HC003B08_R.csv", delimiter=",", skiprows=1)
    after = np.loadtxt(tmp_path / "b" / "Straight_HC003B08_R.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "a" / "Straight_HC003B08_R.csv").read_text().splitlines()[0].split(",")
    assert header == ["time_s", *SCHEMA.names]
    np.testing.assert_allclose(before[:3, 0], [0.0, 0.001, 0.002])
    changed = np.flatnonzero((before != after).any(axis=1))
    assert changed[0] == 1500 and before[changed[0], 0] == pytest.approx(1.5)
