"""The bundled default model `models/focalgatednet/1/`: one fixed recipe, rebuilt bit-for-bit.

`focalgatednet-anchored-slope` (FocalGatedNet's compact preset as a correction over persistence plus a
learned per-step share of the velocity: training/models/anchored.py; of issue 10's variants, the one
with the lowest validation loss on the synthetic benchmark, and the best on its test split at every
horizon within 5%, records/2026-12-accuracy-interpolated/accuracy.md) on the fixed-seed synthetic benchmark (the paper's 40 channels in
schema order, 128 samples in, 100 steps of the 1 kHz knee angle out), trained by the paper's protocol
with the training budget reduced to minutes on 2 CPU cores, then exported fp32 + int8. Everything that
could vary between runs is pinned: the data seed, the training seed, and torch's thread count (float
sums are only reproducible for a fixed thread count; one thread also trains fastest on a shared
2-core machine). A demonstration model: retrain on real recordings before relying on it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from pathlib import Path


@dataclass(frozen=True)
class Recipe:
    name: str = "focalgatednet"  # what the service, tests and clients ask for; the manifest's architecture says which variant
    arch: str = "focalgatednet-anchored-slope"
    preset: str = "compact"
    data: str = "synthetic"
    subjects: int = 2
    minutes: float = 2.0
    data_seed: int = 0
    protocol: str = "paper"
    train_stride: int = 1
    eval_stride: int = 7  # prime to the held 200 Hz IMU's 5-frame period: every phase of it is scored
    epochs: int = 6  # the paper's budget (10 epochs over every window at 1e-4) cut to minutes on 2 cores:
    lr: float = 1e-3  # a larger first step (still halved every epoch) makes up for far fewer steps
    max_train_windows: int | None = 4096  # random training windows per epoch
    max_val_windows: int | None = 1024
    seed: int = 0
    runs: int = 1
    int8_method: str = "static"
    torch_threads: int = 1


def build_bundled(out_dir: str | Path, recipe: Recipe = Recipe(), checkpoint_path: str | Path | None = None,
                  progress: bool = True) -> dict:
    """Train by `recipe` and export into `out_dir` (keeping the checkpoint when a path is given)."""
    import tempfile

    import torch

    from kneecast.export.artifact import export_checkpoint, windows_from_dataset
    from kneecast.gait.windows import WindowSpec
    from kneecast.training.config import DataConfig, TrainConfig
    from kneecast.training.data import build_dataset, load_trials
    from kneecast.training.train import train_model

    out_dir = Path(out_dir)
    torch.set_num_threads(recipe.torch_threads)
    data = DataConfig(data=(recipe.data,), subjects=recipe.subjects, minutes=recipe.minutes, data_seed=recipe.data_seed,
                      protocol=recipe.protocol, train_stride=recipe.train_stride, eval_stride=recipe.eval_stride)
    trials = load_trials(data)
    spec = WindowSpec()  # the paper's contract: 128 in, label 64, 100 out
    train = TrainConfig(epochs=recipe.epochs, lr=recipe.lr, lr_decay=0.5, patience=3, budget_min=0, keep_untrained=False, runs=recipe.runs, seed=recipe.seed, max_train_windows=recipe.max_train_windows,
                        max_val_windows=recipe.max_val_windows, device="cpu", progress=progress)
    with tempfile.TemporaryDirectory() as tmp:
        checkpoint = train_model(recipe.arch, trials, spec, recipe.preset, train, data,
                                 out_checkpoint=checkpoint_path or Path(tmp) / "checkpoint.pt")
    dataset = build_dataset(trials, spec, data, source=data.describe())
    return export_checkpoint(
        checkpoint, out_dir, windows_from_dataset(dataset), name=recipe.name, int8_method=recipe.int8_method,
        recipe={"command": "make model", **asdict(recipe)},
    )


def recipe_from_args(args) -> Recipe:
    """The default recipe with any command-line overrides (a quick build for development)."""
    changes = {k: getattr(args, k) for k in ("epochs", "max_train_windows") if getattr(args, k) is not None}
    return replace(Recipe(), **changes)
