"""Windows over trial arrays, the paper's splits, and per-channel z-normalisation.

A window is `seq_len` input frames (all channels) followed by `pred_len` future values of the target
channel. The decoder's `label_len` overlap is the tail of the input window, so it needs no extra data:
models build their decoder input from the window itself. Windows are strided views over the trial
arrays (no copy of every window); only a batch is ever materialised.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class WindowSpec:
    seq_len: int = 128  # input frames (128 ms at 1 kHz)
    label_len: int = 64  # decoder overlap: the last label_len input frames
    pred_len: int = 100  # future target frames (1..100 ms ahead)
    stride: int = 1  # frames between consecutive window starts

    def __post_init__(self) -> None:
        if min(self.seq_len, self.pred_len, self.stride) < 1 or not 0 <= self.label_len <= self.seq_len:
            raise ValueError(f"invalid window spec {self}")

    @property
    def span(self) -> int:
        return self.seq_len + self.pred_len

    def count(self, n_frames: int) -> int:
        """How many whole windows fit in `n_frames` consecutive frames."""
        return max(0, (n_frames - self.span) // self.stride + 1)


def window_views(array: np.ndarray, target_index: int, spec: WindowSpec) -> tuple[np.ndarray, np.ndarray]:
    """Zero-copy views: inputs [N, seq_len, C] and future targets [N, pred_len] over a [T, C] array."""
    array = np.ascontiguousarray(array)
    n = spec.count(len(array))
    row, col = array.strides
    inputs = np.lib.stride_tricks.as_strided(
        array, shape=(n, spec.seq_len, array.shape[1]), strides=(row * spec.stride, row, col), writeable=False
    )
    future = np.lib.stride_tricks.as_strided(
        array[spec.seq_len :, target_index], shape=(n, spec.pred_len), strides=(row * spec.stride, row), writeable=False
    )
    return inputs, future


@dataclass(frozen=True)
class Segment:
    """A contiguous time slice [start, stop) of one trial; no window crosses its ends."""

    trial: int
    start: int
    stop: int


class WindowSet:
    """All windows of a list of segments, indexable as one sequence of (input, future) pairs."""

    def __init__(self, arrays: list[np.ndarray], segments: list[Segment], target_index: int, spec: WindowSpec):
        self.spec = spec
        self.target_index = target_index
        self.arrays = arrays
        self.segments = [s for s in segments if spec.count(s.stop - s.start) > 0]
        self.views = [window_views(arrays[s.trial][s.start : s.stop], target_index, spec) for s in self.segments]
        self.offsets = np.cumsum([0] + [len(x) for x, _ in self.views])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(segment number, window number inside that segment) of a global window index."""
        if not 0 <= index < len(self):
            raise IndexError(index)
        part = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return part, index - int(self.offsets[part])

    def batch(self, indices: np.ndarray | list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Materialise a batch: inputs [B, seq_len, C] and futures [B, pred_len], float32 copies."""
        pairs = [self.locate(int(i)) for i in indices]
        inputs = np.stack([self.views[p][0][w] for p, w in pairs])
        future = np.stack([self.views[p][1][w] for p, w in pairs])
        return inputs, future

    def frames(self) -> list[np.ndarray]:
        """The [T, C] slices the windows are drawn from (what normalisation is fitted on)."""
        return [self.arrays[s.trial][s.start : s.stop] for s in self.segments]


@dataclass(frozen=True)
class Split:
    train: list[Segment]
    val: list[Segment]
    test: list[Segment]


def chronological_split(lengths: list[int], train: float = 0.8, val: float = 0.1) -> Split:
    """The paper's protocol, per trial: the first `train` of each trial trains, the rest tests, and
    the last `val` (a fraction of the whole trial) of the training part validates. Splitting each
    trial (not the concatenated timeline) keeps every gait mode in every split."""
    if not 0 < val < train < 1:
        raise ValueError(f"need 0 < val < train < 1, got train={train} val={val}")
    parts = Split([], [], [])
    for trial, n in enumerate(lengths):
        fit_end, train_end = int(n * (train - val)), int(n * train)
        parts.train.append(Segment(trial, 0, fit_end))
        parts.val.append(Segment(trial, fit_end, train_end))
        parts.test.append(Segment(trial, train_end, n))
    return parts


def leave_one_subject_out(subjects: list[str], held_out: str | list[str], lengths: list[int], val: float = 0.1,
                          val_subjects: list[str] = ()) -> Split:
    """Test on the `held_out` people (one, or several), train on the others. Validation (early stopping,
    model selection) uses the `val_subjects` people whole, who then never train; without them, the last
    `val` of each training trial. Either way no validation window comes from a test person."""
    held_out = [held_out] if isinstance(held_out, str) else list(held_out)
    for role, people in (("held-out", held_out), ("validation", val_subjects)):
        unknown = [p for p in people if p not in subjects]
        if unknown:
            raise ValueError(f"{role} subject(s) {unknown} not in the data ({sorted(set(subjects))})")
    both = sorted(set(held_out) & set(val_subjects))
    if both:
        raise ValueError(f"subject(s) {both} are both test and validation people; a test person must stay untouched")
    parts = Split([], [], [])
    for trial, (subject, n) in enumerate(zip(subjects, lengths)):
        if subject in held_out:
            parts.test.append(Segment(trial, 0, n))
        elif subject in val_subjects:
            parts.val.append(Segment(trial, 0, n))
        elif val_subjects:
            parts.train.append(Segment(trial, 0, n))
        else:
            fit_end = int(n * (1 - val))
            parts.train.append(Segment(trial, 0, fit_end))
            parts.val.append(Segment(trial, fit_end, n))
    if not parts.train:
        raise ValueError("no subject is left to train on")
    return parts


@dataclass(frozen=True)
class Normalizer:
    """Per-channel z-normalisation. Fitted on training frames only; travels with the model."""

    mean: tuple[float, ...]
    std: tuple[float, ...]

    @classmethod
    def fit(cls, frames: list[np.ndarray], min_std: float = 1e-6) -> "Normalizer":
        total = sum(len(f) for f in frames)
        if total == 0:
            raise ValueError("cannot fit normalisation on zero frames")
        mean = sum(f.sum(axis=0, dtype=np.float64) for f in frames) / total
        var = sum(((f - mean) ** 2).sum(axis=0, dtype=np.float64) for f in frames) / total
        std = np.maximum(np.sqrt(var), min_std)
        return cls(tuple(float(v) for v in mean), tuple(float(v) for v in std))

    def apply(self, x: np.ndarray) -> np.ndarray:
        return ((x - np.asarray(self.mean, np.float32)) / np.asarray(self.std, np.float32)).astype(np.float32)

    def invert_target(self, y: np.ndarray, target_index: int) -> np.ndarray:
        return y * self.std[target_index] + self.mean[target_index]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Normalizer":
        return cls(tuple(data["mean"]), tuple(data["std"]))
