"""A glance at the synthetic benchmark: a few strides of each activity (knee, one EMG, one gyro)."""

from __future__ import annotations

import numpy as np

# (title, mode, window start s, window end s): windows sit inside the activity in synth's trial plans.
VIEWS = (
    ("level ground (from standing)", "levelground", 0.5, 5.5),
    ("ramp ascent", "ramp", 5.0, 10.0),
    ("stair ascent", "stair", 4.5, 9.5),
    ("stair descent", "stair", 15.5, 20.5),
    ("treadmill", "treadmill", 5.0, 10.0),
)


def plot_synthetic(path: str, seed: int = 0, emg: str = "vastuslateralis", gyro: str = "shank_Gyro_Z") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kneecast.gait.synth import generate_trials

    trials = generate_trials(subjects=1, minutes=0.5, seed=seed)
    first = {}
    for trial in trials:
        first.setdefault(trial.mode, trial)
    fig, axes = plt.subplots(3, len(VIEWS), figsize=(3.4 * len(VIEWS), 7), sharey="row", squeeze=False)
    for col, (title, mode, t0, t1) in enumerate(VIEWS):
        trial = first[mode]
        rows = slice(int(t0 * trial.sample_rate_hz), int(t1 * trial.sample_rate_hz))
        t = np.arange(rows.start, rows.stop) / trial.sample_rate_hz
        axes[0, col].plot(t, trial.target[rows], color="C0", lw=1.2)
        axes[0, col].set_title(f"{title}\n{trial.subject} {trial.name}", fontsize=9)
        axes[1, col].plot(t, trial.channel(emg)[rows], color="C3", lw=0.4)
        axes[2, col].plot(t, trial.channel(gyro)[rows], color="C2", lw=0.8)
        axes[2, col].set_xlabel("time in trial (s)")
    axes[0, 0].set_ylabel("knee flexion (deg)")
    axes[1, 0].set_ylabel(f"EMG {emg} (mV)")
    axes[2, 0].set_ylabel(f"{gyro} (rad/s)")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    fig.suptitle("kneecast synthetic gait (seed %d): knee, EMG leading it, IMU consistent with it" % seed, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
