"""The synthetic benchmark: file layout and rates, determinism, loader round trip, and the physiology
the paper's experiment depends on (EMG leads the knee and carries information about its future)."""

import subprocess
import sys

import numpy as np
import pytest

from kneecast.gait.camargo import load_camargo, read_table
from kneecast.gait.schema import paper_schema
from kneecast.gait.synth import COLUMNS, EMG, RATES, _smooth, generate_trials, write_camargo_tree
from tests.common import REPO

SCHEMA = paper_schema()


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    files = write_camargo_tree(root, subjects=2, minutes=0.25, seed=3)
    return root, files


def test_every_file_has_camargo_layout_columns_and_native_rate(tree):
    root, files = tree
    modes = set()
    for path in files:
        subject, date, mode, sensor = path.relative_to(root).parts[:4]
        assert subject.startswith("AB") and path.suffix == ".csv"
        modes.add(mode)
        names, values = read_table(path)
        assert names == ["Header", *COLUMNS[sensor]], path
        header = values[:, 0]
        assert header[0] > 50.0  # absolute time, as in the release, not starting at 0
        assert np.allclose(np.diff(header), 1.0 / RATES[sensor], atol=2e-4), path
    assert modes == {"levelground", "ramp", "stair", "treadmill"}
    # Channel names in files are exactly the schema's names, group by group.
    for group in ("emg", "gon", "imu"):
        assert list(COLUMNS[group]) == [c.name for c in SCHEMA.by_group(group)]


def test_loader_reads_the_tree_back_at_1khz_with_40_channels(tree, tmp_path):
    root, files = tree
    trials = load_camargo(root, cache_dir=tmp_path / "cache")
    assert len(trials) * 3 == len(files)
    in_memory = {(t.subject, t.name): t for t in generate_trials(subjects=2, minutes=0.25, seed=3)}
    for trial in trials:
        assert trial.data.shape[1] == 40 and trial.data.dtype == np.float32 and trial.sample_rate_hz == 1000.0
        reference = in_memory[(trial.subject, trial.name)]
        assert trial.data.shape == reference.data.shape
        # Files hold rounded values (4-6 decimals); otherwise the two paths are the same code.
        assert np.abs(trial.data - reference.data).max() < 2e-3
    cached = load_camargo(root, cache_dir=tmp_path / "cache")
    assert all(np.array_equal(a.data, b.data) for a, b in zip(trials, cached))


def test_same_seed_gives_byte_identical_files_and_another_seed_does_not(tmp_path):
    a = write_camargo_tree(tmp_path / "a", subjects=1, minutes=0.2, seed=11, modes=("levelground", "stair"))
    b = write_camargo_tree(tmp_path / "b", subjects=1, minutes=0.2, seed=11, modes=("levelground", "stair"))
    c = write_camargo_tree(tmp_path / "c", subjects=1, minutes=0.2, seed=12, modes=("levelground", "stair"))
    assert [p.relative_to(tmp_path / "a") for p in a] == [p.relative_to(tmp_path / "b") for p in b]
    assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b))
    assert any(x.read_bytes() != z.read_bytes() for x, z in zip(a, c) if x.name == z.name)


def test_knee_ranges_are_physiological_per_mode():
    trials = generate_trials(subjects=2, minutes=0.5, seed=0)
    peak = {}
    for t in trials:
        peak.setdefault(t.mode, []).append(np.percentile(t.target, 99.5))
        assert np.percentile(t.target, 1) > -10.0  # no hyperextension beyond offsets and noise
    assert 55.0 < np.median(peak["treadmill"]) < 75.0  # level swing peak ~60-70 deg
    assert 80.0 < np.median(peak["stair"]) < 100.0  # stairs reach ~85-95 deg
    level = next(t for t in trials if t.mode == "treadmill")
    imu = level.channel("shank_Accel_X")
    assert 0.8 < np.median(imu) < 1.3  # the upright shank's long axis feels ~1 g of gravity


def _lead_ms(trial, muscles, sign, max_lag=200):
    """Lag (ms) that maximises the cross-correlation of the muscles' EMG envelope at t with the knee
    acceleration they drive at t + lag (extensors: extension acceleration)."""
    fs = trial.sample_rate_hz
    envelope = sum(_smooth(np.abs(trial.channel(m)).astype(np.float64), 50) for m in muscles)
    knee = _smooth(_smooth(trial.target.astype(np.float64), 31), 31)  # goniometer noise off
    drive = np.maximum(sign * _smooth(np.gradient(np.gradient(knee, 1 / fs), 1 / fs), 25), 0.0)
    e, d, n = envelope - envelope.mean(), drive - drive.mean(), len(envelope)
    lags = np.arange(-max_lag, max_lag + 1)
    xcorr = [np.dot(e[max(0, -k) : n - max(0, k)], d[max(0, k) : n - max(0, -k)]) for k in lags]
    return int(lags[int(np.argmax(xcorr))]) * 1000.0 / fs


def test_emg_envelope_leads_knee_movement_by_an_electromechanical_delay():
    trials = generate_trials(subjects=2, minutes=0.5, seed=5, modes=("levelground", "treadmill", "stair"))
    for trial in trials:
        lead = _lead_ms(trial, ["vastusmedialis", "vastuslateralis", "rectusfemoris"], sign=-1.0)
        assert 30.0 <= lead <= 100.0, (trial.subject, trial.name, lead)
        # and it measures the generator's own delay, not an artefact of smoothing
        assert abs(lead - 1000.0 * trial.notes["emg_delay_s"]) < 15.0


def test_emg_tells_a_linear_probe_what_the_knee_does_next():
    """60 ms ahead, knee history alone vs knee history + EMG envelopes (least squares, held-out trials)."""
    horizon = 60
    trials = generate_trials(subjects=1, minutes=1.0, seed=1)

    def features(trial, with_emg):
        knee = trial.target.astype(np.float64)
        at = np.arange(200, len(knee) - horizon, 5)
        cols = [knee[at - d] for d in (0, 5, 10, 20, 40, 80)] + [np.ones(len(at))]
        if with_emg:
            cols += [_smooth(np.abs(trial.channel(m)).astype(np.float64), 40)[at] for m in EMG]
        return np.column_stack(cols), knee[at + horizon] - knee[at]

    def rmse(with_emg):
        fit = [features(t, with_emg) for t in trials[::2]]
        test = [features(t, with_emg) for t in trials[1::2]]
        w = np.linalg.lstsq(np.concatenate([x for x, _ in fit]), np.concatenate([y for _, y in fit]), rcond=None)[0]
        x, y = np.concatenate([x for x, _ in test]), np.concatenate([y for _, y in test])
        return float(np.sqrt(np.mean((x @ w - y) ** 2)))

    assert rmse(with_emg=True) < 0.8 * rmse(with_emg=False)  # measured: 1.60 vs 2.51 deg


def test_kneecast_synth_command_writes_tree_and_figure(tmp_path):
    png = tmp_path / "gait.png"
    run = subprocess.run(
        [sys.executable, "-m", "kneecast", "synth", str(tmp_path / "out"), "--subjects", "1", "--minutes", "0.2",
         "--seed", "2", "--plot", str(png)],
        capture_output=True, text=True, cwd=REPO, timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert "wrote 12 files" in run.stdout  # 12 s of each of 4 modes: one trial each, 3 sensors
    assert len(list((tmp_path / "out").rglob("*.csv"))) == 12
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
