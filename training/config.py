"""What a training run is made of, as dataclasses, and the command-line flags generated from them.

`kneecast train` and `kneecast experiment` take one flag per field (`max_train_windows` becomes
`--max-train-windows`, a bool `progress` becomes `--progress/--no-progress`), so every default lives in
one place: the dataclass. A checkpoint records its `DataConfig`, which is all that `kneecast export`
needs to rebuild the exact windows the model was tested on. Torch-free: building the command line
never imports torch.
"""

from __future__ import annotations

import argparse
import types
import typing
from dataclasses import dataclass, field, fields, replace

from kneecast.gait.windows import WindowSpec
from kneecast.training.zoo import ARCHITECTURES

PROTOCOLS = ("paper", "loso")
KNEE_FLEXION = ("positive", "negative")


def option(default, help: str, **argparse_kwargs):
    """A dataclass field with the help text (and argparse extras such as `choices`) of its flag."""
    return field(default=default, metadata={"help": help, **argparse_kwargs})


@dataclass(frozen=True)
class DataConfig:
    """Which recordings, how to read them and how to split them: enough to rebuild every window."""

    data: tuple[str, ...] = option(("synthetic",), "'synthetic' (the fixed-seed benchmark), recording files, or "
                                   "directories: Camargo layout, C3D files, or text files of one --format")
    format: str | None = option(None, "how the recordings' columns or labels map onto the schema: a FORMAT.json file or "
                                "a bundled name (biomechzoo, uci_lowerlimb); `kneecast data inspect` writes a skeleton")
    schema: str | None = option(None, "channel schema: a SCHEMA.json file or a bundled name (paper40, uci4emg, ...); "
                                "default: the format's, or paper40")
    knee_flexion: str | None = option(None, "sign of knee flexion in the recordings (default: the format's; "
                                      "Camargo: positive)", choices=KNEE_FLEXION)
    subjects: int = option(2, "synthetic: subjects to generate")
    minutes: float = option(2.0, "synthetic: minutes of every mode per subject")
    data_seed: int = option(0, "synthetic: generator seed")
    protocol: str = option("paper", "paper: one subject, chronological split; loso: leave one subject out",
                           choices=PROTOCOLS)
    subject: str | None = option(None, "paper: the subject used (default: the first); loso: the test subject(s) "
                                 "held out, comma-separated (default: the last)")
    val_subjects: str | None = option(None, "loso: comma-separated validation people, held out from training and used "
                                      "for early stopping and selection (default: the last --val-frac of each "
                                      "training trial)")
    train_frac: float = option(0.8, "paper protocol: the first fraction of each trial trains, the rest tests")
    val_frac: float = option(0.1, "validation: this fraction of each trial, taken from the end of train")
    emg_envelope: bool = option(False, "turn the schema's EMG channels into envelopes (band-pass, rectify, low-pass: "
                                "kneecast.gait.transforms); the manifest records it and the service applies it to "
                                "streamed raw EMG")
    train_stride: int = option(1, "frames between training windows (1: every window)")
    eval_stride: int = option(1, "frames between validation/test windows")

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", tuple(self.data))  # a checkpoint or JSON may hand back a list

    @property
    def test_people(self) -> list[str]:
        return [s for s in (self.subject or "").split(",") if s]

    @property
    def validation_people(self) -> list[str]:
        return [s for s in (self.val_subjects or "").split(",") if s]

    @property
    def synthetic(self) -> bool:
        return self.data == ("synthetic",)

    def describe(self) -> str:
        """The data source in words (a checkpoint's and a manifest's `training_data.source`)."""
        if self.synthetic:
            return f"synthetic (subjects={self.subjects}, minutes={self.minutes}, seed={self.data_seed})"
        return ", ".join(self.data)


@dataclass(frozen=True)
class TrainConfig:
    """How one model trains. The defaults converge on a recording of any size without tuning: an epoch is
    a fresh random draw of `max_train_windows` windows (all of them when fewer), the rate starts at 1e-3
    and decays gently, and training stops when the validation loss has not improved for `patience`
    epochs or the `budget_min` is spent, keeping the best epoch. The paper's recipe (1e-4 halved every
    epoch, 10 epochs over every window) is `--lr 1e-4 --lr-decay 0.5 --epochs 10 --max-train-windows 0`
    less the budget; at 1e-4 and 4 epochs the compact models stay near their initialisation on a
    small recording (issue 30's measurements)."""

    epochs: int = option(30, "at most this many epochs")
    lr: float = option(1e-3, "initial learning rate (paper: 1e-4)")
    lr_decay: float = option(0.8, "multiplies the learning rate after every epoch (paper: 0.5)")
    patience: int = option(3, "epochs without validation improvement before stopping (the best epoch is kept)")
    budget_min: float = option(10.0, "wall-clock minutes of training, all runs together: no epoch starts that would "
                               "end past it (0: no limit). A stop by budget depends on the machine's speed; the "
                               "training log records it")
    batch_size: int = option(32, "windows per step")
    runs: int = option(1, "independent seeds; the best by validation loss is kept (paper: 10)")
    keep_untrained: bool = option(True, "model selection includes the untrained model (epoch 0): a model that starts "
                                  "as a floor (focalgatednet-anchored-slope: persistence) then never ends worse than it on validation")
    seed: int = option(0, "training seed")
    max_train_windows: int | None = option(4096, "a fresh random subset of this many windows per epoch (0: all)")
    max_val_windows: int | None = option(1024, "a fixed evenly spaced subset for validation (0: all)")
    device: str = option("auto", "auto (CUDA when present) | cpu | cuda")
    bf16: bool = option(False, "bf16 autocast (CPU AMX or GPU); keep only if metrics hold")
    progress: bool = option(True, "progress bar with loss and windows/s")
    overrides: dict = field(default_factory=dict)  # model config overrides (passed to the builder); no flag

    def __post_init__(self) -> None:  # 0 on the command line means "no limit", as None does in code
        for name in ("max_train_windows", "max_val_windows"):
            if getattr(self, name) == 0:
                object.__setattr__(self, name, None)


@dataclass(frozen=True)
class AdaptConfig:
    """The adaptation recipe: every weight from the base's at a tenth of training's first rate, for
    about a minute on 2 cores. `seconds` of the wearer's timeline adapt; the rest is held out."""

    seconds: float = option(30.0, "seconds of the wearer's recording (the first, in time) to adapt on; the rest is "
                            "held out to decide on and to recalibrate the intervals")
    stop_frac: float = option(0.2, "the last share of the adaptation seconds that stops training (the base competes)")
    lr: float = option(1e-4, "learning rate of every weight (training's default is 1e-3)")
    lr_decay: float = option(0.8, "multiplies the learning rate after every epoch")
    epochs: int = option(20, "at most this many epochs")
    patience: int = option(2, "epochs without improvement on the stop part before stopping")
    budget_s: float = option(60.0, "wall-clock seconds of training: no epoch starts that would end past it")
    max_train_windows: int = option(2048, "a fresh random subset of this many windows per epoch (0: all)")
    seed: int = option(0, "training seed")

    def train_config(self) -> TrainConfig:
        return TrainConfig(epochs=self.epochs, lr=self.lr, lr_decay=self.lr_decay, patience=self.patience,
                           budget_min=self.budget_s / 60.0, keep_untrained=True, seed=self.seed,
                           max_train_windows=self.max_train_windows, max_val_windows=1024, device="cpu", progress=False)


@dataclass(frozen=True)
class ExperimentConfig:
    # Every window can train (3200 random ones per epoch) and be scored: validation and test take up to
    # max_val_windows / test_windows of them, evenly spaced, so a long recording stays cheap and a short one's
    # validation part keeps all its windows (a stride of 7 left 49 on UCI: too few to stop a model on).
    data_config: DataConfig = DataConfig(train_stride=1, eval_stride=1)
    spec: WindowSpec = WindowSpec(128, 64, 100)
    preset: str = option("compact", "model size preset: compact | paper")
    archs: tuple[str, ...] = option(tuple(ARCHITECTURES), "architectures to compare (space- or comma-separated)",
                                    separator=",")
    # per model, the budget is what is left of `budget_min` shared among the models still to train
    train: TrainConfig = TrainConfig(max_train_windows=3200, max_val_windows=512)
    budget_min: float = option(30.0, "wall-clock minutes for the whole experiment: each model trains within an "
                               "equal share of what is left (0: no limit; each model then has --epochs)")
    test_windows: int | None = option(2000, "evenly spaced test windows evaluated (default: all)")
    timing_runs: int = option(200, "batch-1 forward passes timed per model")
    threads: int | None = option(None, "torch intra-op threads (default: torch's choice)")
    plot_seconds: float = option(1.5, "length of the predicted-vs-true stretch in the figure")

    @classmethod
    def tiny(cls) -> "ExperimentConfig":
        """Seconds on 2 cores: for the test suite and a smoke check, not for conclusions."""
        return cls(data_config=DataConfig(subjects=1, minutes=0.1, train_stride=20, eval_stride=50),
                   spec=WindowSpec(32, 16, 100),
                   train=TrainConfig(epochs=1, max_train_windows=64, max_val_windows=64, progress=False), budget_min=0,
                   test_windows=64, timing_runs=5, plot_seconds=0.5, threads=1)

    def with_(self, **changes) -> "ExperimentConfig":
        """A copy with fields changed by name: its own (first: `budget_min` is the experiment's), or those of
        its data, window or training config."""
        own = {f.name for f in fields(self)}
        for name in ("data_config", "spec", "train"):
            nested = getattr(self, name)
            mine = {k: changes.pop(k) for k in [f.name for f in fields(nested)] if k in changes and k not in own}
            changes[name] = replace(nested, **mine)
        if "archs" in changes:
            changes["archs"] = tuple(changes["archs"])
        return replace(self, **changes)

    def reductions(self, dataset) -> list[str]:
        """What this run does differently from the paper's experiment on `dataset` (a training.data.Dataset), in words."""
        out = []
        if self.preset != "paper":
            out.append(f"`{self.preset}` preset instead of the paper's sizes (d_model 512, 8 heads, 3+2 layers, d_ff 2048)")
        out.append("one model per architecture trained at pred_len 100 and evaluated at every horizon "
                   "(the paper trained one model per horizon)")
        t, d = self.train, self.data_config
        if t.runs < 10:
            out.append(f"{t.runs} run(s) per model instead of 10 (best by validation)")
        if (t.lr, t.lr_decay, t.epochs) != (1e-4, 0.5, 10):
            out.append(f"Adam at {t.lr:g}, x{t.lr_decay:g} per epoch, at most {t.epochs} epochs (early stop after "
                       f"{t.patience} without improvement) instead of the paper's 1e-4 halved per epoch for 10 epochs")
        if self.budget_min:
            out.append(f"a wall-clock budget of {self.budget_min:g} min for the whole experiment, shared equally among "
                       "the models still to train (a model stopped by it says so in its training log)")
        if d.train_stride > 1:
            out.append(f"training windows every {d.train_stride} frames instead of every frame")
        if t.max_train_windows is not None:
            out.append(f"{t.max_train_windows} random training windows per epoch "
                       f"(of {dataset.summary['windows']['train']} at that stride)")
        if t.max_val_windows is not None:
            out.append(f"validation on {t.max_val_windows} evenly spaced windows")
        if d.eval_stride > 1 or self.test_windows is not None:
            out.append(f"test windows every {d.eval_stride} frames"
                       + (f", {self.test_windows} of them evenly spaced" if self.test_windows else ""))
        if dataset.schema.n_channels != 40:
            out.append(f"{dataset.schema.n_channels} input channels ({', '.join(dataset.schema.names)}) instead of the paper's 40")
        if d.synthetic:
            out.append(f"synthetic gait (kneecast synth: {d.subjects} subjects x {d.minutes} min of every mode, "
                       f"seed {d.data_seed}) instead of the Camargo recordings")
        return out


# --- flags ----------------------------------------------------------------------------------------

def add_flags(parser: argparse.ArgumentParser, config, skip: tuple[str, ...] = (), helps: dict | None = None) -> None:
    """One `--flag` per init field of dataclass instance `config` (whose values the help shows as the
    defaults); nested dataclasses, dicts and `skip` get none. A flag not given leaves its field alone."""
    hints = typing.get_type_hints(type(config))
    for f in fields(config):
        kind = _without_none(hints[f.name])
        if f.name in skip or not f.init or not (kind in (int, float, str, bool) or typing.get_origin(kind) is tuple):
            continue
        meta = dict(f.metadata)
        meta.pop("separator", None)
        help_text = meta.pop("help", (helps or {}).get(f.name, ""))
        if "default" not in help_text:
            help_text = f"{help_text} (default: {_shown(getattr(config, f.name))})"
        kwargs = dict(default=argparse.SUPPRESS, help=help_text, **meta)
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(kind) is tuple:
            kwargs.update(nargs="+", type=typing.get_args(kind)[0])
        else:
            kwargs["type"] = kind
        parser.add_argument("--" + f.name.replace("_", "-"), dest=f.name, **kwargs)


def given(args: argparse.Namespace, config_cls) -> dict:
    """The fields of `config_cls` set on the command line, as keyword arguments for `replace`."""
    out = {}
    for f in fields(config_cls):
        if hasattr(args, f.name):
            value = getattr(args, f.name)
            separator = f.metadata.get("separator")
            if separator:
                value = tuple(part for item in value for part in item.split(separator) if part)
            out[f.name] = tuple(value) if isinstance(value, list) else value
    return out


def _without_none(kind):
    """`int | None` -> int; other types unchanged."""
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return next(a for a in typing.get_args(kind) if a is not type(None))
    return kind


def _shown(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return " ".join(map(str, value)) if len(value) <= 4 else f"all {len(value)}"
    return str(value)
