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


def specs_of(streams):
    rates = (RATE, IMU_FS, RATE)
    return [StreamSpec(name, rate, values.shape[1]) for name, rate, (_, values) in zip(("emg", "imu", "gon"), rates, streams)]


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
def test_online_alignment_of_in_order_streams_matches_offline_sample_and_hold(chunk_s):
    streams = raw_streams()
    specs = specs_of(streams)
    first, online, events = run_online(Aligner(specs, RATE), streams, chunk_s)
    assert events == []
    assert first == int(np.ceil(max(t[0] for t, _ in streams) * RATE - 1e-9))
    offline = align_offline(streams, specs, RATE, first, len(online))
    assert np.array_equal(online, offline)  # the same samples picked: bit-identical
    # every tick before a stream's next sample is due is out, and no more
    due = min(times[-1] + 1 / rate for (times, _), rate in zip(streams, (RATE, IMU_FS, RATE)))
    assert first + len(online) - 1 == int(np.ceil(due * RATE - 1e-6)) - 1


def test_no_frame_depends_on_a_later_sample():
    """A step injected into every stream from time t on changes no frame before t, online or offline."""
    streams = raw_streams(1.0)
    specs = specs_of(streams)
    step_s = 0.5123
    stepped = [(times, values + 50.0 * (times >= step_s)[:, None]) for times, values in streams]
    first, before, _ = run_online(Aligner(specs, RATE), streams, 0.013)
    _, after, _ = run_online(Aligner(specs, RATE), stepped, 0.013)
    ticks = (first + np.arange(len(before))) / RATE
    assert np.array_equal(before[ticks < step_s], after[ticks < step_s])
    assert not np.array_equal(before[ticks >= step_s], after[ticks >= step_s])
    offline = align_offline(stepped, specs, RATE, first, len(before))
    assert np.array_equal(offline[ticks < step_s], before[ticks < step_s])


def test_shuffled_chunks_still_ahead_of_the_output_are_sorted_in():
    streams = raw_streams(2.0)
    specs = specs_of(streams)
    rng = np.random.default_rng(0)
    first, online, events = run_online(Aligner(specs, RATE), streams, 0.02, order=rng.permutation)
    assert events == []
    np.testing.assert_array_equal(online, align_offline(streams, specs, RATE, first, len(online)))


def test_a_late_stream_is_waited_for_at_most_the_slowest_period():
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
    assert events[0].seq == int(np.ceil((imu[0][99] + 1 / IMU_FS) * RATE - 1e-6))  # the first tick its next sample was due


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
    # the ticks emitted before the stream was back: the pause less one period (its last sample covers that) and
    # less the wait for a late stream
    assert pause_ms - wait_ms - period_ms - 1 <= held.frames <= pause_ms
    columns = slice(sum(s.n_channels for s in specs[:stream]), sum(s.n_channels for s in specs[: stream + 1]))
    rows = online[held.seq - first : held.seq - first + held.frames, columns]
    assert np.all(rows == rows[0])  # sample-and-hold of the last value before the pause
    after = held.seq + held.frames + 10 - first
    reference = align_offline(streams, specs, RATE, first + after, len(online) - after)
    np.testing.assert_array_equal(online[after:], reference)  # back to the offline frames right after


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
    np.testing.assert_array_equal(rest.frames, align_offline(streams, specs, RATE, rest.first_seq, len(rest.frames)))


def test_an_on_time_slow_stream_never_delays_a_frame():
    """Lookahead 0: the 200 Hz IMU's newest sample covers the ticks until its next one is due, so the
    frames go out as far as the 1 kHz streams reach, with the IMU's newest sample at or before each."""
    streams = raw_streams(1.0)
    specs = specs_of(streams)
    aligner = Aligner(specs, RATE)
    emg, imu, gon = streams
    aligner.push(0, emg[0][:500], emg[1][:500])
    aligner.push(2, gon[0][:500], gon[1][:500])
    on_time = int(np.searchsorted(imu[0], emg[0][499], side="right"))  # every IMU sample at or before the EMG's newest
    aligner.push(1, imu[0][:on_time], imu[1][:on_time])
    out = aligner.advance()
    assert out.events == []
    assert out.first_seq + len(out.frames) - 1 == int(np.floor(emg[0][499] * RATE + 1e-9))  # nothing waits for the IMU
    imu_columns = slice(specs[0].n_channels, specs[0].n_channels + specs[1].n_channels)
    ticks = (out.first_seq + np.arange(len(out.frames))) / RATE
    newest_before = np.searchsorted(imu[0][:on_time], ticks + 1e-12, side="right") - 1
    np.testing.assert_allclose(out.frames[:, imu_columns], imu[1][newest_before].astype(np.float32), atol=1e-6)


def test_100_ppm_of_drift_over_10_minutes_causes_no_gap_and_no_reset():
    """A device clock 100 ppm fast, mapped onto the local clock by an LSL-style time_correction that
    is re-measured every 2 s (so the corrected timestamps step back by 0.2 ms at each update)."""
    from kneecast.lsl.bench import simulate_drift

    run = simulate_drift(minutes=10.0, drift=100e-6, update_s=2.0)
    assert 55 < run["apart_ms"] < 65  # the two clocks are ~60 ms apart after 10 minutes
    assert run["events"] == []  # no hold, no reset, no dropped sample
    assert run["contiguous"] and run["frames"] >= run["expected_frames"] - 10
    # a corrected timestamp up to 0.2 ms off moves a sample across a tick at most where it lies within 0.2 ms of
    # one: then the frame holds the neighbouring sample, off by one 200 Hz step of a 1.1 Hz sine (<= 0.035)
    assert run["worst_error"] <= 2 * np.pi * 1.1 / IMU_FS + 1e-6
    assert run["frames_on_another_sample"] <= 0.25 * run["frames"]


def test_after_a_reset_a_late_stream_never_makes_a_tick_go_out_twice():
    """A stream silent past max_hold_s whose delayed samples then arrive: those before the newest
    emitted tick are dropped, and the one at it starts no second copy of that tick."""
    specs = [StreamSpec("a", RATE, 1), StreamSpec("b", RATE, 1)]
    aligner = Aligner(specs, RATE, max_wait_s=0.02, max_hold_s=0.5)
    ticks = np.arange(0, 3000) / RATE
    seqs = []

    def take(out):
        if out.first_seq is not None:
            seqs.extend(range(out.first_seq, out.first_seq + len(out.frames)))

    for k in range(0, 3000, 10):
        aligner.push(0, ticks[k : k + 10], ticks[k : k + 10, None])
        if k < 1000:  # b on time for the first second, then its samples come only after a long stall
            aligner.push(1, ticks[k : k + 10], ticks[k : k + 10, None])
        elif k == 2000:
            aligner.push(1, ticks[1000:2010], ticks[1000:2010, None])
        elif k > 2000:
            aligner.push(1, ticks[k : k + 10], ticks[k : k + 10, None])
        take(aligner.advance())
    assert np.all(np.diff(seqs) > 0), "a tick was emitted twice"
    assert seqs[-1] >= 2980


def test_a_clock_hours_from_its_origin_starts_on_the_tick_of_its_first_sample():
    """LSL's clock is the machine's uptime: 13 h in, tick k / rate can round one float step below the
    sample taken at that instant, below a fixed 1e-12 s tolerance; the aligner raised there once (in CI)."""
    t0 = 48365.679000000004  # np.ceil(t0 * 1000 - 1e-9) / 1000 is 7.3e-12 s below it
    assert np.ceil(t0 * RATE - 1e-9) / RATE < t0 - 1e-12
    aligner = Aligner([StreamSpec("knee", RATE, 1)], RATE)
    aligner.push(0, t0 + np.arange(50) / RATE, np.arange(50, dtype=np.float64)[:, None])
    out = aligner.advance()
    assert out.first_seq == 48365679 and out.frames[0, 0] == 0.0 and len(out.frames) >= 49
