"""The online multi-rate aligner (gait/alignment.py, docs/lsl.md "Alignment") on simulated streams."""

from __future__ import annotations

import numpy as np
import pytest

from kneecast.gait.alignment import Aligner, StreamSpec, align_offline
from kneecast.gait.synth import IMU_FS, simulate

RATE = 1000.0


def raw_streams(seconds: float = 4.0):
    """A synthetic trial as its sensors record it: EMG and goniometers at 1 kHz, IMU at 200 Hz, 2 ms behind."""
    raw = next(simulate(subjects=1, minutes=seconds / 60.0, seed=5, modes=("levelground",)))
    origin = np.floor(raw.streams["emg"][0][0])  # the generator's clock starts mid-session; keep its sub-second phase
    return [(times - origin, values) for times, values in (raw.streams[sensor] for sensor in ("emg", "imu", "gon"))]


def specs_of(streams, methods=("linear", "linear", "linear")):
    rates = (RATE, IMU_FS, RATE)
    return [StreamSpec(name, rate, values.shape[1], method)
            for name, rate, (_, values), method in zip(("emg", "imu", "gon"), rates, streams, methods)]


def run_online(aligner: Aligner, streams, chunk_s: float, until_s: float | None = None, order=None):
    """Deliver every stream in chunks of chunk_s seconds, all streams per round (like one bridge poll);
    returns (first seq, frames, events)."""
    first, frames, events = None, [], []
    end = until_s if until_s is not None else max(t[-1] for t, _ in streams) + chunk_s
    for start in np.arange(0.0, end, chunk_s):
        for index, (times, values) in enumerate(streams):
            mask = (times >= start) & (times < start + chunk_s)
            if mask.any():
                picked = np.flatnonzero(mask) if order is None else order(np.flatnonzero(mask))
                events += aligner.push(index, times[picked], values[picked])
        out = aligner.advance()
        events += out.events
        if out.first_seq is not None:
            if first is None:
                first = out.first_seq
            assert out.first_seq == first + sum(len(f) for f in frames), "frames are contiguous in seq"
            frames.append(out.frames)
    return first, np.concatenate(frames), events


@pytest.mark.parametrize("chunk_s", [0.001, 0.013, 0.05])
def test_online_alignment_of_in_order_streams_matches_offline_interpolation(chunk_s):
    streams = raw_streams()
    specs = specs_of(streams)
    first, online, events = run_online(Aligner(specs, RATE), streams, chunk_s)
    assert events == []
    assert first == int(np.ceil(max(t[0] for t, _ in streams) * RATE - 1e-9))
    offline = align_offline(streams, specs, RATE, first, len(online))
    assert np.abs(online - offline).max() <= 1e-3 * np.abs(offline).max(axis=0).clip(1.0).min()
    assert np.abs(online - offline).max() < 1e-5  # in fact float32 rounding only
    # every tick the slowest stream covers is out, and no more
    last_imu = streams[1][0][-1]
    assert first + len(online) - 1 == int(np.floor(min(last_imu, streams[0][0][-1]) * RATE + 1e-9))


def test_shuffled_chunks_still_ahead_of_the_output_are_sorted_in():
    streams = raw_streams(2.0)
    specs = specs_of(streams)
    rng = np.random.default_rng(0)
    first, online, events = run_online(Aligner(specs, RATE), streams, 0.02, order=rng.permutation)
    assert events == []
    np.testing.assert_allclose(online, align_offline(streams, specs, RATE, first, len(online)), atol=1e-5)


def test_lookahead_never_exceeds_the_slowest_period():
    streams = raw_streams(1.0)
    aligner = Aligner(specs_of(streams), RATE)
    assert aligner.max_wait_s == pytest.approx(1 / IMU_FS)
    emg, imu, gon = streams
    aligner.push(0, *(a[:800] for a in emg))
    aligner.push(2, *(a[:800] for a in gon))
    aligner.push(1, *(a[:100] for a in imu))  # IMU up to ~0.497 s, the others to 0.799 s
    out = aligner.advance()
    newest = emg[0][799]
    last = out.first_seq + len(out.frames) - 1
    assert last == int(np.floor((newest - aligner.max_wait_s) * RATE + 1e-9))  # waited exactly max_wait_s, no more
    held = [e for e in aligner.advance().events]
    assert held == []  # the hold run is reported when the IMU resumes
    aligner.push(1, *(a[100:] for a in imu))
    aligner.push(0, *(a[800:] for a in emg))
    aligner.push(2, *(a[800:] for a in gon))
    events = aligner.advance().events
    assert [(e.stream, e.action) for e in events] == [("imu", "held")]
    assert events[0].seq == int(np.floor(imu[0][99] * RATE)) + 1


def pause(streams, index: int, from_s: float, seconds: float):
    times, values = streams[index]
    keep = (times < from_s) | (times >= from_s + seconds)
    out = list(streams)
    out[index] = (times[keep], values[keep])
    return out


@pytest.mark.parametrize("pause_ms", [50, 200, 500])
@pytest.mark.parametrize("stream", [0, 1])
def test_a_pause_of_50_to_500_ms_is_held_and_reported_once(pause_ms, stream):
    streams = pause(raw_streams(3.0), stream, 1.0, pause_ms / 1000)
    specs = specs_of(streams)
    first, online, events = run_online(Aligner(specs, RATE), streams, 0.01)
    assert [(e.stream, e.action) for e in events] == [(specs[stream].name, "held")]
    held = events[0]
    period_ms, wait_ms = 1000 / specs[stream].rate_hz, 1000 / IMU_FS
    # the ticks emitted before the stream was back: the pause less the lookahead (the rest is interpolated across it)
    assert pause_ms - wait_ms - period_ms - 1 <= held.frames <= pause_ms + period_ms
    columns = slice(sum(s.n_channels for s in specs[:stream]), sum(s.n_channels for s in specs[: stream + 1]))
    rows = online[held.seq - first : held.seq - first + held.frames, columns]
    assert np.all(rows == rows[0])  # sample-and-hold of the last value before the pause
    after = held.seq + held.frames + 10 - first
    reference = align_offline(streams, specs, RATE, first + after, len(online) - after)
    np.testing.assert_allclose(online[after:], reference, atol=1e-5)  # back to interpolation right after


def test_a_pause_longer_than_max_hold_resets_and_resumes_at_the_stream_s_next_sample():
    streams = pause(raw_streams(4.0), 1, 1.0, 1.5)
    aligner = Aligner(specs_of(streams), RATE, max_hold_s=1.0)
    seqs, events = [], []
    for start in np.arange(0.0, 4.0, 0.01):
        for index, (times, values) in enumerate(streams):
            mask = (times >= start) & (times < start + 0.01)
            aligner.push(index, times[mask], values[mask])
        out = aligner.advance()
        events += out.events
        if out.first_seq is not None:
            seqs += range(out.first_seq, out.first_seq + len(out.frames))
    assert [(e.stream, e.action, e.frames) for e in events] == [("imu", "reset", 1000)]
    jumps = np.flatnonzero(np.diff(seqs) != 1)
    assert len(jumps) == 1
    resumed = seqs[jumps[0] + 1]
    first_after = streams[1][0][streams[1][0] >= 2.5][0]
    assert resumed == int(np.ceil(first_after * RATE - 1e-9))
    assert seqs[jumps[0]] == events[0].seq + 999


def test_late_samples_are_dropped_and_never_rewrite_emitted_frames():
    streams = raw_streams(1.0)
    specs = specs_of(streams)
    aligner = Aligner(specs, RATE)
    t0 = streams[0][0][0]
    for index, (times, values) in enumerate(streams):
        aligner.push(index, times[times < t0 + 0.5], values[times < t0 + 0.5])
    out = aligner.advance()
    emitted = out.first_seq + len(out.frames) - 1
    emg_t, emg_v = streams[0]
    late = (emg_t > t0 + 0.3) & (emg_t < t0 + 0.4)
    events = aligner.push(0, emg_t[late], emg_v[late] + 100.0)
    assert [(e.stream, e.action, e.seq, e.frames) for e in events] == [("emg", "dropped", emitted, int(late.sum()))]
    for index, (times, values) in enumerate(streams):
        aligner.push(index, times[times >= t0 + 0.5], values[times >= t0 + 0.5])
    rest = aligner.advance()
    assert rest.first_seq == emitted + 1 and rest.events == []
    np.testing.assert_allclose(rest.frames, align_offline(streams, specs, RATE, rest.first_seq, len(rest.frames)), atol=1e-5)


def test_hold_streams_never_delay_a_frame_and_hold_their_newest_sample():
    streams = raw_streams(1.0)
    specs = specs_of(streams, methods=("linear", "hold", "linear"))
    aligner = Aligner(specs, RATE)
    emg, imu, gon = streams
    aligner.push(0, emg[0][:500], emg[1][:500])
    aligner.push(2, gon[0][:500], gon[1][:500])
    aligner.push(1, imu[0][:60], imu[1][:60])  # the IMU 0.2 s behind the others
    out = aligner.advance()
    assert out.events == []
    assert out.first_seq + len(out.frames) - 1 == int(np.floor(emg[0][499] * RATE + 1e-9))  # nothing waits for it
    imu_columns = slice(specs[0].n_channels, specs[0].n_channels + specs[1].n_channels)
    ticks = (out.first_seq + np.arange(len(out.frames))) / RATE
    newest_before = np.searchsorted(imu[0][:60], ticks + 1e-12, side="right") - 1
    np.testing.assert_allclose(out.frames[:, imu_columns], imu[1][newest_before].astype(np.float32), atol=1e-6)


def test_100_ppm_of_drift_over_10_minutes_causes_no_gap_and_no_reset():
    """A device clock 100 ppm fast, mapped onto the local clock by an LSL-style time_correction that
    is re-measured every 2 s (so the corrected timestamps step back by 0.2 ms at each update)."""
    from kneecast.lsl.bench import simulate_drift

    run = simulate_drift(minutes=10.0, drift=100e-6, update_s=2.0)
    assert 55 < run["apart_ms"] < 65  # the two clocks are ~60 ms apart after 10 minutes
    assert run["events"] == []  # no hold, no reset, no dropped sample
    assert run["contiguous"] and run["frames"] >= run["expected_frames"] - 10
    # error = slope x (correction error <= 0.2 ms) + linear interpolation of a 1.1 Hz sine sampled at 200 Hz
    assert run["worst_error"] < 2e-3
