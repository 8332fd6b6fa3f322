"""Windows, splits and normalisation on generated trials: zero-copy views, no window across a split
boundary, statistics from the training split only."""

import numpy as np
import pytest

from kneecast.gait.synth import generate_trials
from kneecast.gait.windows import Normalizer, WindowSet, WindowSpec, chronological_split, leave_one_subject_out, window_views

SPEC = WindowSpec(seq_len=128, label_len=64, pred_len=100, stride=7)


@pytest.fixture(scope="module")
def trials():
    return generate_trials(subjects=2, minutes=0.2, seed=4, modes=("levelground", "stair"))


def _indexed(trials):
    """Copies of the trial arrays whose first and target columns hold the frame number, so each window
    reveals exactly which frames it was cut from."""
    arrays = []
    for t in trials:
        a = t.data.copy()
        a[:, 0] = a[:, t.schema.target_index] = np.arange(len(a), dtype=np.float32)
        arrays.append(a)
    return arrays


def _assert_inside(windows: WindowSet, segments):
    assert len(windows) > 0
    by_segment = dict(enumerate(windows.segments))
    for i in range(len(windows)):
        part, _ = windows.locate(i)
        seg = by_segment[part]
        x, y = windows.batch([i])
        frames = np.concatenate([x[0, :, 0], y[0]])
        assert seg.start <= frames.min() and frames.max() < seg.stop, (seg, frames.min(), frames.max())
        assert np.array_equal(frames, np.arange(frames[0], frames[0] + SPEC.span))  # contiguous, in order
    assert set(windows.segments) <= set(segments)


def test_no_window_crosses_a_chronological_split_boundary(trials):
    arrays = _indexed(trials)
    split = chronological_split([len(a) for a in arrays])
    target = trials[0].schema.target_index
    for part in (split.train, split.val, split.test):
        _assert_inside(WindowSet(arrays, part, target, SPEC), part)
    for tr, va, te in zip(split.train, split.val, split.test):  # the parts tile each trial in time order
        assert tr.start == 0 and tr.stop == va.start and va.stop == te.start and te.stop == len(arrays[tr.trial])


def test_leave_one_subject_out_keeps_the_held_out_subject_out_of_training(trials):
    arrays = _indexed(trials)
    subjects = [t.subject for t in trials]
    split = leave_one_subject_out(subjects, "AB07", [len(a) for a in arrays])
    assert {subjects[s.trial] for s in split.test} == {"AB07"}
    assert {subjects[s.trial] for s in split.train + split.val} == {"AB06"}
    target = trials[0].schema.target_index
    _assert_inside(WindowSet(arrays, split.train, target, SPEC), split.train)
    _assert_inside(WindowSet(arrays, split.val, target, SPEC), split.val)


def test_named_test_and_validation_people_never_share_a_window_with_training():
    subjects = ["A", "A", "B", "C", "D", "D", "E"]
    lengths = [1000] * len(subjects)
    split = leave_one_subject_out(subjects, ["B", "E"], lengths, val_subjects=["D"])
    people = lambda part: {subjects[s.trial] for s in part}  # noqa: E731
    assert people(split.test) == {"B", "E"} and people(split.val) == {"D"} and people(split.train) == {"A", "C"}
    assert all((s.start, s.stop) == (0, 1000) for s in split.train + split.val + split.test)  # whole trials
    with pytest.raises(ValueError, match=r"\['D'\] are both test and validation people"):
        leave_one_subject_out(subjects, ["D"], lengths, val_subjects=["D"])
    with pytest.raises(ValueError, match=r"validation subject\(s\) \['Z'\] not in the data"):
        leave_one_subject_out(subjects, ["B"], lengths, val_subjects=["Z"])


def test_windows_are_zero_copy_views(trials):
    data = trials[0].data
    inputs, future = window_views(data, trials[0].schema.target_index, SPEC)
    assert np.shares_memory(inputs, data) and np.shares_memory(future, data)
    assert inputs.shape == (SPEC.count(len(data)), SPEC.seq_len, data.shape[1]) and future.shape[1] == SPEC.pred_len
    k = 5
    np.testing.assert_array_equal(inputs[k], data[k * SPEC.stride : k * SPEC.stride + SPEC.seq_len])
    target = data[:, trials[0].schema.target_index]
    np.testing.assert_array_equal(future[k], target[k * SPEC.stride + SPEC.seq_len : k * SPEC.stride + SPEC.span])
    assert not inputs.flags.writeable


def test_normalisation_uses_training_frames_only(trials):
    arrays = [t.data for t in trials]
    split = chronological_split([len(a) for a in arrays])
    target = trials[0].schema.target_index
    train = WindowSet(arrays, split.train, target, SPEC)
    norm = Normalizer.fit(train.frames())
    frames = np.concatenate([a[s.start : s.stop] for a, s in zip(arrays, split.train)]).astype(np.float64)
    np.testing.assert_allclose(norm.mean, frames.mean(0), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(norm.std, np.maximum(frames.std(0), 1e-6), rtol=1e-5, atol=1e-6)
    # Corrupting the test and validation parts changes nothing; corrupting training changes the fit.
    spoiled = [a.copy() for a in arrays]
    for a, s in zip(spoiled, split.train):
        a[s.stop :] += 1000.0
    assert Normalizer.fit(WindowSet(spoiled, split.train, target, SPEC).frames()) == norm
    for a, s in zip(spoiled, split.train):
        a[s.start : s.stop] += 1.0
    assert Normalizer.fit(WindowSet(spoiled, split.train, target, SPEC).frames()) != norm
    # Normalised training data is standardised; the knee round-trips through the inverse.
    z = norm.apply(frames.astype(np.float32))
    assert np.abs(z.mean(0)).max() < 1e-3 and np.abs(z[:, target].std() - 1.0) < 1e-3
    np.testing.assert_allclose(norm.invert_target(z[:, target], target), frames[:, target], atol=1e-3)
    assert Normalizer.from_dict(norm.to_dict()) == norm
