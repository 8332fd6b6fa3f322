"""From recorded trials to the three window sets a model trains, validates and tests on.

The split is decided on raw frames (the paper's chronological 80/20 per trial of one subject, or
leave-one-subject-out), the normaliser is fitted on the training frames only, and the windows are
views over the normalised arrays. Evaluation turns normalised outputs back into degrees with the
same normaliser, so every metric is in the knee's own unit.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from kneecast.gait.generic import TEXT_SUFFIXES
from kneecast.gait.schema import KNEE_FLEXION_POSITIVE, ChannelSchema
from kneecast.gait.windows import Normalizer, Split, WindowSet, WindowSpec, chronological_split, leave_one_subject_out
from kneecast.training.config import PROTOCOLS, DataConfig
from kneecast.training.models.config import ModelShape

log = logging.getLogger(__name__)


@dataclass
class Dataset:
    schema: ChannelSchema
    spec: WindowSpec  # the model's windows (seq_len, label_len, pred_len); strides are per split
    normalizer: Normalizer
    train: WindowSet
    val: WindowSet
    test: WindowSet
    summary: dict = field(default_factory=dict)

    @property
    def shape(self) -> ModelShape:
        return ModelShape(self.spec, self.schema.n_channels, self.schema.target_index)

    def to_degrees(self, y: np.ndarray) -> np.ndarray:
        """Normalised target values -> knee angle in degrees."""
        return self.normalizer.invert_target(np.asarray(y, np.float64), self.schema.target_index)


def _check(trials: list) -> ChannelSchema:
    if not trials:
        raise ValueError("no trials given")
    schema = trials[0].schema
    for trial in trials:
        if trial.schema.names != schema.names:
            raise ValueError(f"trial {trial.name!r} (subject {trial.subject}) has channels {trial.schema.names}, "
                             f"expected {schema.names} like trial {trials[0].name!r}")
        if trial.data.ndim != 2 or trial.data.shape[1] != schema.n_channels:
            raise ValueError(f"trial {trial.name!r}: data shape {trial.data.shape}, expected [T, {schema.n_channels}]")
        bad = ~np.isfinite(trial.data)
        if bad.any():
            row, col = map(int, np.argwhere(bad)[0])
            raise ValueError(f"trial {trial.name!r}: {int(bad.sum())} non-finite values, first at frame {row} "
                             f"channel {schema.names[col]!r}")
    return schema


def _split(trials: list, config: DataConfig) -> tuple[list, Split]:
    subjects = [t.subject for t in trials]
    if config.protocol == "paper":
        subject = config.subject if config.subject is not None else subjects[0]
        chosen = [t for t in trials if t.subject == subject]
        if not chosen:
            raise ValueError(f"subject {subject!r} is not in the data ({sorted(set(subjects))})")
        return chosen, chronological_split([len(t.data) for t in chosen], config.train_frac, config.val_frac)
    if config.protocol == "loso":
        held_out = config.test_people or [subjects[-1]]
        return trials, leave_one_subject_out(subjects, held_out, [len(t.data) for t in trials], config.val_frac,
                                             config.validation_people)
    if config.val_subjects:
        raise ValueError("--val-subjects needs --protocol loso (the paper protocol validates on each trial's end)")
    raise ValueError(f"unknown protocol {config.protocol!r}; known: {', '.join(PROTOCOLS)}")


def build_dataset(trials: list, spec: WindowSpec, config: DataConfig = DataConfig(), source: str = "") -> Dataset:
    """Split `trials` (gait.recording.Trial) by `config.protocol`, normalise on train, window each split."""
    schema = _check(trials)
    chosen, split = _split(trials, config)
    raw = [t.data for t in chosen]
    train_spec, eval_spec = replace(spec, stride=config.train_stride), replace(spec, stride=config.eval_stride)
    normalizer = Normalizer.fit(WindowSet(raw, split.train, schema.target_index, train_spec).frames())
    arrays = [normalizer.apply(a) for a in raw]
    sets = {name: WindowSet(arrays, getattr(split, name), schema.target_index, train_spec if name == "train" else eval_spec)
            for name in ("train", "val", "test")}
    for name, windows in sets.items():
        if len(windows) == 0:
            raise ValueError(f"the {name} split holds no whole window of {spec.span} frames "
                             f"(trials of {[len(a) for a in raw]} frames); use longer recordings or shorter windows")
    summary = {
        "source": source,
        "protocol": config.protocol,
        "subjects": sorted({t.subject for t in chosen}),
        "held_out": sorted({chosen[s.trial].subject for s in split.test}) if config.protocol == "loso" else None,
        "validation_people": config.validation_people or None,
        "trials_per_split": {name: sorted({chosen[s.trial].name for s in getattr(split, name)}) for name in ("train", "val", "test")},
        "trials": len(chosen),
        "modes": sorted({t.mode for t in chosen}),
        "frames": {name: int(sum(len(f) for f in sets[name].frames())) for name in sets},
        "windows": {name: len(sets[name]) for name in sets},
        "train_stride": config.train_stride,
        "eval_stride": config.eval_stride,
    }
    return Dataset(schema, replace(spec, stride=1), normalizer, sets["train"], sets["val"], sets["test"], summary)


def load_trials(config: DataConfig = DataConfig()) -> list:
    """The trials `config.data` names: "synthetic" (the fixed-seed generator: `subjects` x `minutes` of
    every mode), or any mix of recording files and directories (a Camargo-layout tree, a folder of C3D
    files, or a folder of delimited-text files of `config.format`)."""
    schema = ChannelSchema.load(config.schema) if config.schema else None
    if config.synthetic:
        from kneecast.gait.synth import generate_trials

        return generate_trials(subjects=config.subjects, minutes=config.minutes, seed=config.data_seed, schema=schema)
    if "synthetic" in config.data:
        raise ValueError(f"--data {' '.join(config.data)}: 'synthetic' cannot be mixed with recordings")
    trials, c3d, text = [], [], []
    for item in map(Path, config.data):
        if item.is_dir():
            if any(item.glob("*.c3d")):
                c3d += sorted(item.glob("*.c3d"))
            elif any(p.is_dir() for p in item.iterdir()):
                from kneecast.gait.camargo import load_camargo

                trials += load_camargo(item, schema, knee_flexion=config.knee_flexion or KNEE_FLEXION_POSITIVE)
            else:
                found = sorted(p for p in item.iterdir() if p.suffix.lower() in TEXT_SUFFIXES)
                if not found:
                    raise ValueError(f"--data {item}: no recordings in it (C3D files, a Camargo-layout tree, or "
                                     f"text files ending {', '.join(TEXT_SUFFIXES)})")
                text += found
        elif item.is_file():
            (c3d if item.suffix.lower() == ".c3d" else text).append(item)
        else:
            raise ValueError(f"--data {item}: no such file or directory (nor 'synthetic')")
    if c3d:
        trials += _load_c3d(c3d, config)
    if text:
        trials += _load_text_files(text, config)
    specs = preprocessing(config, trials[0].schema) if trials else None
    if specs:
        from kneecast.gait.transforms import transform_trial

        trials = [transform_trial(trial, specs) for trial in trials]
    return trials


def preprocessing(config: DataConfig, schema: ChannelSchema) -> list[dict] | None:
    """The transform specs `config` asks for on recordings of `schema` (a manifest's `preprocessing`)."""
    if not config.emg_envelope:
        return None
    emg = [c.name for c in schema.by_group("emg")]
    if not emg:
        raise ValueError(f"--emg-envelope: schema {schema.name!r} has no channel of group 'emg'")
    from kneecast.gait.transforms import emg_envelope

    return emg_envelope(emg, schema.sample_rate_hz)


def _format(paths: list[Path], config: DataConfig, kind: str):
    from kneecast.gait.format import bundled_formats, load_format

    if config.format is None:
        raise ValueError(f"--data {paths[0]}: {kind} recordings need --format FORMAT (which columns or labels are which "
                         f"channels, the rates, the knee sign; bundled: {', '.join(bundled_formats())}; "
                         f"`kneecast data inspect {paths[0]}` writes a skeleton)")
    overrides = {k: v for k, v in (("schema", config.schema), ("knee_flexion", config.knee_flexion)) if v is not None}
    fmt = load_format(config.format, **overrides)
    family = "c3d" if kind == "C3D" else "text"
    if fmt.format != family:
        raise ValueError(f"--data {paths[0]}: --format {config.format} is a {fmt.format} format; {kind} recordings "
                         f"need a \"format\": \"{family}\" one")
    return fmt


def _load_text_files(paths: list[Path], config: DataConfig) -> list:
    from kneecast.gait.format import NoFileMatches, SubjectRule
    from kneecast.gait.generic import load_text

    fmt = _format(paths, config, "delimited-text")
    try:
        assigned, skipped = SubjectRule(fmt.subject).assign(sorted(paths), default_mode="generic")
    except NoFileMatches as error:  # the rule is the format's: say which file holds it
        raise ValueError(f"--format {config.format}: {error}") from None
    for path, why in skipped.items():
        log.warning("%s: skipped: %s", path, why)
    return [load_text(path, fmt, subject=subject, mode=mode) for path, (subject, mode) in assigned.items()]


def _load_c3d(paths: list[Path], config: DataConfig) -> list:
    try:
        from kneecast.gait.c3d import load_c3d
    except ModuleNotFoundError as error:
        if error.name != "kneecast.gait.c3d":
            raise ValueError(f"--data {paths[0]}: reading C3D files needs the {error.name!r} package") from None
        raise ValueError(f"--data {paths[0]}: this kneecast has no C3D loader (kneecast.gait.c3d)") from None
    from kneecast.gait.format import NoFileMatches

    fmt = _format(paths, config, "C3D")
    try:
        return load_c3d(paths, fmt)
    except NoFileMatches as error:  # the rule is the format's: say which file holds it
        raise ValueError(f"--format {config.format}: {error}") from None
