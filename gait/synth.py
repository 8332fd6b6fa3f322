"""A synthetic stand-in for the Camargo et al. (2021) recordings, realistic where the paper's experiment
depends on it.

Each trial is a plan of activities (standing, level walking, ramp and stair ascent/descent) driving a
gait-phase oscillator with stride-to-stride variability. Joint angles are periodic functions of phase
per activity, blended smoothly at transitions; IMU signals come from a planar leg model of the same
angles (gyro = segment angular velocity, accel = specific force in the segment frame) plus noise and
bias. EMG is band-limited (20-400 Hz) noise whose envelope follows muscle activation that LEADS the
movement by a per-subject electromechanical delay (40-90 ms): knee flexors/extensors fire with the knee
angular acceleration that will happen one delay later, plus phase-locked bursts. That lead is what lets
a model with EMG beat extrapolation of the knee angle alone.

Conventions of the generated data (also written into the CSV files): knee, hip and ankle sagittal
angles are flexion/dorsiflexion POSITIVE in degrees (kneecast's convention, so the Camargo loader reads
generated trees with `knee_flexion="positive"`, its default). IMU axes per segment: X along the
segment pointing proximally (foot: towards the toes), Y anterior (foot: up), Z lateral; Gyro_Z is the
sagittal angular velocity (positive = segment rotating forward/flexing), accel in g, gyro in rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kneecast.gait.recording import Trial
from kneecast.gait.schema import ChannelSchema, paper_schema

MODES = ("levelground", "ramp", "stair", "treadmill")
FS = 1000.0  # EMG and goniometer rate
IMU_FS = 200.0
IMU_CLOCK_OFFSET_S = 0.002  # the IMU's first sample lags the EMG clock, as separate devices do
G = 9.81

EMG = ("gastrocmed", "tibialisanterior", "soleus", "vastusmedialis", "vastuslateralis", "rectusfemoris",
       "bicepsfemoris", "semitendinosus", "gracilis", "gluteusmedius", "rightexternaloblique")
GON = ("ankle_sagittal", "ankle_frontal", "knee_sagittal", "hip_sagittal", "hip_frontal")
SEGMENTS = ("foot", "shank", "thigh", "trunk")
IMU = tuple(f"{s}_{q}_{a}" for s in SEGMENTS for q in ("Accel", "Gyro") for a in "XYZ")
COLUMNS = {"emg": EMG, "gon": GON, "imu": IMU}
RATES = {"emg": FS, "gon": FS, "imu": IMU_FS}

Bumps = tuple[tuple[float, float, float], ...]  # (amplitude, phase of peak, concentration)


@dataclass(frozen=True)
class Activity:
    """One locomotion activity: joint curves over the gait cycle (0 = right heel strike, stance ~60%)."""

    period_s: float  # stride period at normal speed
    stride_m: float  # horizontal progression per stride
    rise_m: float  # elevation gained per stride
    knee: tuple[float, Bumps]  # (base, bumps) in degrees, flexion positive
    hip: tuple[float, Bumps]
    ankle: tuple[float, Bumps]  # dorsiflexion positive


# Shapes follow the classic normative curves (Winter; Camargo et al. 2021 Fig. 3): level walking
# ~3 deg at heel strike, ~18 deg loading peak at 14%, near-extension at 40%, ~62 deg swing peak at 72%.
ACTIVITIES = {
    "stand": Activity(np.inf, 0.0, 0.0, (4.0, ()), (3.0, ()), (1.0, ())),
    "level": Activity(1.1, 1.35, 0.0,
                      (1.0, ((16.0, 0.14, 7.0), (60.0, 0.72, 3.2))),
                      (-12.0, ((42.0, 0.90, 1.3),)),
                      (0.0, ((-6.0, 0.06, 40.0), (11.0, 0.45, 8.0), (-22.0, 0.64, 25.0), (4.0, 0.85, 6.0)))),
    "ramp_ascent": Activity(1.15, 1.2, 0.12,
                            (4.0, ((12.0, 0.10, 6.0), (60.0, 0.72, 3.0), (14.0, 0.97, 8.0))),
                            (-8.0, ((50.0, 0.90, 1.3),)),
                            (4.0, ((14.0, 0.40, 5.0), (-20.0, 0.64, 25.0), (6.0, 0.85, 6.0)))),
    "ramp_descent": Activity(1.1, 1.2, -0.12,
                             (3.0, ((28.0, 0.18, 6.0), (58.0, 0.72, 3.0))),
                             (-10.0, ((36.0, 0.90, 1.3),)),
                             (-4.0, ((-6.0, 0.06, 30.0), (14.0, 0.50, 6.0), (-14.0, 0.66, 25.0)))),
    "stair_ascent": Activity(1.3, 0.56, 0.34,
                             (8.0, ((82.0, 0.76, 2.0), (45.0, 0.95, 5.0))),
                             (10.0, ((52.0, 0.85, 1.4),)),
                             (2.0, ((12.0, 0.25, 4.0), (-18.0, 0.60, 18.0), (12.0, 0.82, 6.0)))),
    "stair_descent": Activity(1.2, 0.56, -0.34,
                              (8.0, ((80.0, 0.62, 2.5), (10.0, 0.12, 10.0))),
                              (4.0, ((24.0, 0.80, 1.8),)),
                              (-12.0, ((30.0, 0.50, 4.0), (-10.0, 0.95, 10.0)))),
}
ACTIVITY_NAMES = tuple(ACTIVITIES)
SPEEDS = {"slow": 1.18, "normal": 1.0, "fast": 0.86}  # stride-period factors

# Phase-locked activation bursts per muscle (amplitude, phase, concentration), on top of the knee-drive
# coupling below. Timings from the normative EMG literature (Winter 1991).
MUSCLE_BURSTS: dict[str, Bumps] = {
    "gastrocmed": ((1.0, 0.40, 14.0),),
    "tibialisanterior": ((0.9, 0.02, 30.0), (0.5, 0.75, 10.0)),
    "soleus": ((1.0, 0.38, 10.0),),
    "vastusmedialis": ((0.9, 0.07, 25.0),),
    "vastuslateralis": ((0.9, 0.07, 25.0),),
    "rectusfemoris": ((0.6, 0.05, 25.0), (0.4, 0.58, 25.0)),
    "bicepsfemoris": ((0.9, 0.95, 20.0), (0.3, 0.08, 25.0)),
    "semitendinosus": ((0.9, 0.93, 20.0), (0.3, 0.06, 25.0)),
    "gracilis": ((0.5, 0.65, 15.0), (0.4, 0.95, 20.0)),
    "gluteusmedius": ((1.0, 0.10, 14.0),),
    "rightexternaloblique": ((0.4, 0.10, 10.0), (0.4, 0.60, 10.0)),
}
# Which knee-drive sign a muscle follows: +1 flexors (fire with flexion acceleration), -1 extensors.
KNEE_DRIVE = {"vastusmedialis": -1.0, "vastuslateralis": -1.0, "rectusfemoris": -0.7,
              "bicepsfemoris": 1.0, "semitendinosus": 1.0, "gracilis": 0.6, "gastrocmed": 0.5}
DRIVE_SCALE = 4000.0  # deg/s^2 of knee acceleration that means full activation


def _trial_plans(mode: str, seconds: float, rng: np.random.Generator) -> list[tuple[str, list[tuple[str, float, str]]]]:
    """Camargo-like trial names and their activity timelines [(activity, seconds, speed)] for one mode."""
    plans, total, number = [], 0.0, 0
    while not plans or total < seconds - 1.0:  # at least one trial, however short the request
        number += 1
        remaining = seconds - total
        if mode == "levelground":
            direction, speed = ("ccw", "cw")[number % 2], ("slow", "normal", "fast")[(number - 1) % 3]
            walk = min(remaining - 4.0, rng.uniform(20, 30))
            plan = [("stand", 2.0, speed), ("level", max(walk, 3.0), speed), ("stand", 2.0, speed)]
            name = f"levelground_{direction}_{speed}_{number:02d}_01"
        elif mode == "ramp":
            incline, side = 1 + (number - 1) % 6, "rl"[number % 2]
            plan = [("stand", 1.5, "normal"), ("level", 3.0, "normal"), ("ramp_ascent", 6.0, "normal"),
                    ("level", 2.0, "normal"), ("stand", 2.0, "normal"), ("level", 2.0, "normal"),
                    ("ramp_descent", 6.0, "normal"), ("level", 3.0, "normal"), ("stand", 1.5, "normal")]
            name = f"ramp_{incline}_{side}_01_01"
        elif mode == "stair":
            height, side = 1 + (number - 1) % 4, "rl"[number % 2]
            plan = [("stand", 1.5, "normal"), ("level", 2.5, "normal"), ("stair_ascent", 5.0, "normal"),
                    ("level", 2.0, "normal"), ("stand", 2.0, "normal"), ("level", 2.0, "normal"),
                    ("stair_descent", 5.0, "normal"), ("level", 2.5, "normal"), ("stand", 1.5, "normal")]
            name = f"stair_{height}_{side}_{number:02d}_01"
        elif mode == "treadmill":
            speed = ("slow", "normal", "fast")[(number - 1) % 3]
            plan = [("level", max(min(remaining, rng.uniform(25, 35)), 3.0), speed)]
            name = f"treadmill_{number:02d}_01"
        else:
            raise ValueError(f"unknown mode {mode!r}; synth knows {MODES}")
        plans.append((name, plan))
        total += sum(d for _, d, _ in plan)
    return plans


@dataclass(frozen=True)
class Subject:
    name: str
    period: float  # cadence factor
    knee_gain: float
    offsets: dict  # goniometer placement offsets per GON channel, degrees
    muscle_gain: dict  # EMG amplitude per muscle, mV at full activation
    delay_s: float  # electromechanical delay
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    lean_deg: float


def _subject(index: int, rng: np.random.Generator) -> Subject:
    return Subject(
        name=f"AB{6 + index:02d}",
        period=float(rng.normal(1.0, 0.06)),
        knee_gain=float(rng.normal(1.0, 0.07)),
        offsets={c: float(rng.normal(0.0, 1.5 if c == "knee_sagittal" else 2.5)) for c in GON},
        muscle_gain={m: float(0.25 * rng.lognormal(0.0, 0.35)) for m in EMG},
        delay_s=float(rng.uniform(0.040, 0.090)),
        gyro_bias=rng.normal(0.0, 0.02, (len(SEGMENTS), 3)),
        accel_bias=rng.normal(0.0, 0.02, (len(SEGMENTS), 3)),
        lean_deg=float(rng.normal(5.0, 2.0)),
    )


def _von_mises(phase: np.ndarray, bumps: Bumps) -> np.ndarray:
    """Sum of periodic bumps over phase (cycles); each peaks at its amplitude."""
    out = np.zeros_like(phase)
    for amplitude, centre, kappa in bumps:
        out += amplitude * np.exp(kappa * (np.cos(2 * np.pi * (phase - centre)) - 1.0))
    return out


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Moving average along axis -1 with edge padding (a zero-phase low-pass: it shifts nothing)."""
    if width <= 1:
        return x
    pad = width // 2
    padded = np.concatenate([np.repeat(x[..., :1], pad, -1), x, np.repeat(x[..., -1:], width - pad - 1, -1)], -1)
    c = np.cumsum(padded, axis=-1, dtype=np.float64)
    c = np.concatenate([np.zeros(c.shape[:-1] + (1,)), c], -1)
    return (c[..., width:] - c[..., :-width]) / width


def _lead(x: np.ndarray, samples: int) -> np.ndarray:
    """x(t + samples): what the signal will be one delay later (edge-padded)."""
    return np.concatenate([x[..., samples:], np.repeat(x[..., -1:], samples, -1)], -1)


def _band_noise(rng: np.random.Generator, shape: tuple[int, int], low: float = 20.0, high: float = 400.0) -> np.ndarray:
    """Unit-variance Gaussian noise band-limited to [low, high] Hz along the last axis (EMG by default)."""
    spectrum = np.fft.rfft(rng.standard_normal(shape), axis=-1)
    freqs = np.fft.rfftfreq(shape[-1], 1.0 / FS)
    spectrum[..., (freqs < low) | (freqs > high)] = 0.0
    noise = np.fft.irfft(spectrum, n=shape[-1], axis=-1)
    return noise / noise.std(axis=-1, keepdims=True)


@dataclass
class RawTrial:
    """One generated trial as its sensors record it: per sensor folder, its Header clock and columns."""

    subject: str
    mode: str
    name: str
    streams: dict  # sensor -> (header [n] float64 seconds, values [n, c] float64) in COLUMNS order
    truth: dict  # generator ground truth tests can check against, e.g. {"emg_delay_s": 0.065}


def _simulate(subject: Subject, mode: str, name: str, plan, rng: np.random.Generator) -> RawTrial:
    n = int(round(sum(d for _, d, _ in plan) * FS))
    dt = 1.0 / FS
    # Activity weights and speed over time, piecewise then smoothed: transitions take ~0.8 s.
    weights = np.zeros((len(ACTIVITY_NAMES), n))
    speed = np.ones(n)
    start = 0
    for activity, seconds, pace in plan:
        stop = min(n, start + int(round(seconds * FS)))
        weights[ACTIVITY_NAMES.index(activity), start:stop] = 1.0
        speed[start:stop] = SPEEDS[pace]
        start = stop
    weights = _smooth(weights, 800)
    speed = _smooth(speed, 800)
    walking = 1.0 - weights[ACTIVITY_NAMES.index("stand")]

    # Gait-phase oscillator: nominal frequency, then a per-stride jitter of the period (CV ~2.5%).
    freq_nominal = sum(w / (a.period_s * subject.period) for w, a in zip(weights, ACTIVITIES.values())) / speed
    phase0 = np.cumsum(freq_nominal) * dt
    n_strides = int(phase0[-1]) + 3
    jitter = rng.normal(0.0, 0.025, n_strides)
    freq = freq_nominal / (1.0 + jitter[phase0.astype(int)])
    phase = np.cumsum(freq) * dt
    # Per-stride amplitude gain, interpolated smoothly across each stride: EMG knows it in advance.
    stride_gain = rng.normal(1.0, 0.07, int(phase[-1]) + 2)
    k = phase.astype(int)
    s = phase - k
    s = s * s * (3 - 2 * s)
    gain = stride_gain[k] * (1 - s) + stride_gain[k + 1] * s
    amplitude = subject.knee_gain * gain * (1.0 + 0.35 * (1.0 / speed - 1.0))  # faster -> bigger excursions

    def joint(part: str) -> np.ndarray:
        out = np.zeros(n)
        for w, activity in zip(weights, ACTIVITIES.values()):
            if w.max() == 0:
                continue
            base, bumps = getattr(activity, part)
            out += w * (base + amplitude * _von_mises(phase, bumps))
        return out

    knee, hip, ankle = joint("knee"), joint("hip"), joint("ankle")
    sway = _band_noise(rng, (3, n), 0.0, 0.4)  # slow postural drift (smooth: it is differentiated below)
    knee, hip, ankle = knee + sway[0] * 0.5, hip + sway[1] * 0.5, ankle + sway[2] * 0.3
    hip_frontal = walking * (3.0 * np.cos(2 * np.pi * (phase - 0.15))) + sway[1] * 0.3
    ankle_frontal = walking * (4.0 * np.sin(2 * np.pi * (phase - 0.05))) + sway[2] * 0.3

    # Planar leg model: absolute segment pitch (forward positive), hip trajectory, sensor points.
    rad = np.deg2rad
    lean = rad(subject.lean_deg + 8.0 * weights[ACTIVITY_NAMES.index("stair_ascent")]
               + 1.5 * walking * np.cos(4 * np.pi * phase))
    thigh = rad(hip) - 0.5 * lean
    shank = thigh - rad(knee)
    foot = shank - rad(ankle)
    progress = 0.0 if mode == "treadmill" else 1.0  # on a treadmill the body stays put in the lab
    stride = sum(w * a.stride_m for w, a in zip(weights, ACTIVITIES.values()))
    rise = sum(w * a.rise_m for w, a in zip(weights, ACTIVITIES.values()))
    hip_x = progress * np.cumsum(stride * freq) * dt
    hip_y = 0.92 + np.cumsum(rise * freq) * dt + 0.012 * walking * np.cos(4 * np.pi * phase)
    thigh_len, shank_len = 0.42, 0.41
    knee_x, knee_y = hip_x + thigh_len * np.sin(thigh), hip_y - thigh_len * np.cos(thigh)
    ankle_x, ankle_y = knee_x + shank_len * np.sin(shank), knee_y - shank_len * np.cos(shank)
    points = {
        "thigh": (hip_x + 0.5 * thigh_len * np.sin(thigh), hip_y - 0.5 * thigh_len * np.cos(thigh)),
        "shank": (knee_x + 0.5 * shank_len * np.sin(shank), knee_y - 0.5 * shank_len * np.cos(shank)),
        "foot": (ankle_x + 0.06 * np.cos(foot), ankle_y + 0.06 * np.sin(foot)),
        "trunk": (hip_x + 0.35 * np.sin(lean), hip_y + 0.35 * np.cos(lean)),
    }
    pitch = {"thigh": thigh, "shank": shank, "foot": foot, "trunk": lean}
    roll = {"thigh": rad(hip_frontal), "shank": rad(hip_frontal + ankle_frontal) * 0.5,
            "foot": rad(ankle_frontal), "trunk": rad(walking * 2.0 * np.sin(2 * np.pi * phase))}
    imu = []
    for i, seg in enumerate(SEGMENTS):
        x, y = points[seg]
        fx = np.gradient(np.gradient(x, dt), dt) / G  # specific force = acceleration - gravity, in g
        fy = np.gradient(np.gradient(y, dt), dt) / G + 1.0
        th = pitch[seg]
        if seg == "foot":  # X towards the toes, Y up
            ax, ay = fx * np.cos(th) + fy * np.sin(th), -fx * np.sin(th) + fy * np.cos(th)
        else:  # X along the segment towards proximal, Y anterior
            ax, ay = -fx * np.sin(th) + fy * np.cos(th), fx * np.cos(th) + fy * np.sin(th)
        az = np.sin(roll[seg])
        yaw_rate = np.gradient(rad(walking * 4.0 * np.sin(2 * np.pi * phase + i)), dt)
        gyro = (np.gradient(roll[seg], dt), yaw_rate, np.gradient(th, dt))
        imu.append(np.stack([ax, ay, az]) + subject.accel_bias[i][:, None])
        imu.append(np.stack(gyro) + subject.gyro_bias[i][:, None])
    imu = np.concatenate(imu)  # [24, n] on the 1 kHz clock, in IMU column order
    # Heel-strike impact: a damped ~30 Hz ring along the long axis, strongest at the foot.
    strikes = np.zeros(n)
    strikes[1:][(np.diff(np.floor(phase)) > 0) & (walking[1:] > 0.5)] = 1.0
    ring = np.arange(80) / FS
    impact = np.convolve(strikes, np.exp(-ring / 0.012) * np.sin(2 * np.pi * 30.0 * ring))[:n]
    for row, scale in ((0, 1.5), (1, 0.8), (6, 0.9), (7, 0.4), (12, 0.3), (18, 0.15)):
        imu[row] += scale * rng.uniform(0.7, 1.3) * impact
    imu[[0, 1, 2, 6, 7, 8, 12, 13, 14, 18, 19, 20]] += rng.normal(0.0, 0.015, (12, n))  # accel noise, g
    imu[[3, 4, 5, 9, 10, 11, 15, 16, 17, 21, 22, 23]] += rng.normal(0.0, 0.02, (12, n))  # gyro noise

    # Muscle activation leads the movement: the envelope at t is set by the kinematics at t + delay.
    delay = int(round(subject.delay_s * FS))
    knee_drive = _smooth(np.gradient(np.gradient(knee, dt), dt), 25) / DRIVE_SCALE
    future_drive, future_phase, future_walk = _lead(knee_drive, delay), _lead(phase, delay), _lead(walking, delay)
    envelopes = np.empty((len(EMG), n))
    for i, muscle in enumerate(EMG):
        act = 0.05 + future_walk * _von_mises(future_phase, MUSCLE_BURSTS[muscle]) * 0.5
        sign = KNEE_DRIVE.get(muscle)
        if sign is not None:
            act += abs(sign) * np.maximum(np.sign(sign) * future_drive, 0.0)
        envelopes[i] = subject.muscle_gain[muscle] * np.minimum(act, 1.5)
    emg = envelopes * _band_noise(rng, (len(EMG), n)) + 0.004 * _band_noise(rng, (len(EMG), n))

    gon = np.stack([ankle, ankle_frontal, knee, hip, hip_frontal])
    gon += np.array([subject.offsets[c] for c in GON])[:, None] + rng.normal(0.0, 0.15, (len(GON), n))

    t0 = round(float(rng.uniform(100.0, 900.0)), 3)  # Camargo Headers are absolute times
    header = t0 + np.arange(n) / FS
    n_imu = int((n - 1) / FS * IMU_FS - IMU_CLOCK_OFFSET_S * IMU_FS) + 1
    imu_header = t0 + IMU_CLOCK_OFFSET_S + np.arange(n_imu) / IMU_FS
    # The IMU's own samples: the simulated signal read at each IMU sample instant, as the sensor measures it.
    # This makes the recording, not the model's input: loaders hold these samples onto the 1 kHz clock.
    imu_values = np.stack([np.interp(imu_header, header, row) for row in imu], 1)
    return RawTrial(subject.name, mode, name, {"emg": (header, emg.T), "gon": (header, gon.T), "imu": (imu_header, imu_values)},
                    truth={"emg_delay_s": subject.delay_s})


def simulate(subjects: int = 2, minutes: float = 2.0, seed: int = 0, modes: tuple[str, ...] = MODES):
    """Yield RawTrials: `minutes` of every mode for each subject. Deterministic in `seed`."""
    root = np.random.SeedSequence(seed)
    for index, subject_seed in enumerate(root.spawn(subjects)):
        subject_rng, trials_rng = (np.random.default_rng(s) for s in subject_seed.spawn(2))
        subject = _subject(index, subject_rng)
        for mode in modes:
            for name, plan in _trial_plans(mode, minutes * 60.0, trials_rng):
                yield _simulate(subject, mode, name, plan, trials_rng)


def generate_trials(subjects: int = 2, minutes: float = 2.0, seed: int = 0, schema: ChannelSchema | None = None,
                    modes: tuple[str, ...] = MODES) -> list[Trial]:
    """In-memory synthetic trials, aligned exactly as the Camargo loader aligns the written files."""
    from kneecast.gait.camargo import align_streams

    schema = schema or paper_schema()
    trials = []
    for raw in simulate(subjects, minutes, seed, modes):
        streams = {sensor: (h, v, COLUMNS[sensor]) for sensor, (h, v) in raw.streams.items()}
        data = align_streams(streams, schema, where=f"synthetic {raw.subject}/{raw.name}")
        trials.append(Trial(data, schema, raw.subject, raw.mode, raw.name, schema.sample_rate_hz, notes=dict(raw.truth)))
    return trials


# Decimals written per sensor: enough for the sensor's resolution, few enough to keep files small.
DECIMALS = {"header": 4, "emg": 6, "gon": 4, "imu": 5}


def csv_bytes(table: np.ndarray, decimals: list[int]) -> bytes:
    """Rows of fixed-point numbers, comma-separated, as np.savetxt("%.Nf") writes them but built as one
    character matrix: formatting the 200 MB benchmark row by row in Python took most of synth's time."""
    n = len(table)
    chars, keep = [], []
    for j, d in enumerate(decimals):
        scaled = np.rint(table[:, j] * 10.0**d).astype(np.int64)
        magnitude = np.abs(scaled)
        whole = magnitude // 10**d
        width = len(str(int(whole.max()))) if n else 1
        digits = (magnitude[:, None] // 10 ** np.arange(width + d - 1, -1, -1, dtype=np.int64)) % 10 + ord("0")
        used = 1 + (whole[:, None] >= 10 ** np.arange(1, max(width, 2), dtype=np.int64)).sum(1)  # digits of whole
        column = np.empty((n, width + d + 3), np.uint8)  # sign, whole digits, '.', decimals, separator
        column[:, 0] = ord("-")
        column[:, 1 : 1 + width] = digits[:, :width]
        column[:, 1 + width] = ord(".")
        column[:, 2 + width : 2 + width + d] = digits[:, width:]
        column[:, -1] = ord(",") if j < len(decimals) - 1 else ord("\n")
        mask = np.ones(column.shape, bool)
        mask[:, 0] = scaled < 0
        mask[:, 1 : 1 + width] = np.arange(width) >= (width - used)[:, None]  # no leading zeros
        mask[:, 1 + width] = d > 0
        chars.append(column)
        keep.append(mask)
    return np.concatenate(chars, 1)[np.concatenate(keep, 1)].tobytes()


def write_camargo_tree(out_dir: str | Path, subjects: int = 2, minutes: float = 2.0, seed: int = 0,
                       modes: tuple[str, ...] = MODES) -> list[Path]:
    """Write `ABxx/<date>/<mode>/<sensor>/<trial>.csv` (Camargo layout, CSV form); returns the files."""
    out_dir = Path(out_dir)
    written = []
    for raw in simulate(subjects, minutes, seed, modes):
        date = f"{1 + int(raw.subject[2:]) % 12:02d}_{10 + int(raw.subject[2:]) % 18:02d}_18"
        for sensor, (header, values) in raw.streams.items():
            folder = out_dir / raw.subject / date / raw.mode / sensor
            folder.mkdir(parents=True, exist_ok=True)
            path = folder / f"{raw.name}.csv"
            names = ",".join(("Header",) + COLUMNS[sensor]) + "\n"
            rows = csv_bytes(np.column_stack([header, values]), [DECIMALS["header"]] + [DECIMALS[sensor]] * values.shape[1])
            path.write_bytes(names.encode() + rows)
            written.append(path)
    return written
