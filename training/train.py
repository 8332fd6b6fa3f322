"""Training by the paper's protocol, with defaults that converge without tuning; deterministic and resumable.

Adam with a per-epoch learning-rate decay, early stopping after `patience` epochs without a better
validation loss (the best epoch's weights are kept; with `keep_untrained` the untrained model is epoch
0 and competes too), batch 32, MSE on the normalised target, and `runs` independent seeds of which the
best by validation loss wins (the paper uses 10). The rates and sizes are TrainConfig's (the paper's:
1e-4 halved every epoch, 10 epochs over every window).

Budget: no epoch starts that would end past `budget_min` minutes of this invocation's training (the
last epoch's duration is the estimate; the first epoch always runs). A stop by budget is recorded in
the run's log (`"stopped": "budget"`) because it makes the result depend on the machine's speed: a
model that must rebuild bit-for-bit sets `budget_min=0`.

Determinism: run r starts from torch seed (seed, r); epoch e shuffles with numpy seed (seed, r, e) and
re-seeds torch (dropout) the same way, so a run resumed from its end-of-epoch state repeats the
uninterrupted run exactly. The state is written atomically after every epoch next to the output
checkpoint (`<out>.state`) and removed once the checkpoint is written.

Public API (used by export to build the bundled model):
    train_model(arch, trials, spec, preset, config, data, out_checkpoint) -> Checkpoint
    fit(arch, dataset, preset, config, state_path) -> (trained module, training log)
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from kneecast.gait.windows import WindowSpec
from kneecast.training.checkpoint import Checkpoint
from kneecast.training.config import DataConfig, TrainConfig
from kneecast.training.data import Dataset, build_dataset
from kneecast.training.evaluate import against_floors, evaluate, predict
from kneecast.training.zoo import build


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def _val_loss(model, dataset: Dataset, config: TrainConfig, device: str) -> float:
    with torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=config.bf16):
        pred, true = predict(model, dataset.val, device=device, limit=config.max_val_windows)
    return float(((pred - true) ** 2).mean())


def _save_atomic(payload: dict, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _train_epoch(model, optimizer, dataset: Dataset, config: TrainConfig, device: str, run: int, epoch: int) -> float:
    rng = np.random.default_rng([config.seed, run, epoch])
    torch.manual_seed(int(rng.integers(2**31)))  # dropout masks of this epoch
    order = rng.permutation(len(dataset.train))
    if config.max_train_windows is not None:
        order = order[: config.max_train_windows]
    model.train()
    total, seen = 0.0, 0
    bar = tqdm(total=len(order), unit="win", disable=not config.progress, leave=False,
               desc=f"run {run + 1}/{config.runs} epoch {epoch + 1}/{config.epochs}", mininterval=1.0)
    for start in range(0, len(order), config.batch_size):
        x, y = dataset.train.batch(order[start : start + config.batch_size])
        x, y = torch.from_numpy(x).to(device), torch.from_numpy(y).to(device)
        with torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16, enabled=config.bf16):
            loss = torch.nn.functional.mse_loss(model(x).float(), y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total += loss.item() * len(x)
        seen += len(x)
        bar.update(len(x))
        bar.set_postfix(loss=f"{total / seen:.4f}", refresh=False)
    bar.close()
    return total / max(seen, 1)


def _over_budget(config: TrainConfig, started: float, current: dict, runs: list) -> bool:
    """Whether the next epoch would end past the budget (never before a run's first epoch has run)."""
    if not config.budget_min or current["epoch"] == 0:
        return False
    return time.perf_counter() - started + current.get("last_epoch_s", 0.0) > 60.0 * config.budget_min


def fit(arch: str, dataset: Dataset, preset: str = "compact", config: TrainConfig = TrainConfig(),
        state_path: str | Path | None = None, init_state: dict | None = None) -> tuple[torch.nn.Module, dict]:
    """Train `arch` on `dataset` by the paper's protocol; returns the best run's module (eval mode, CPU)
    and a log {"runs": [...], "best_run", "best_val_loss", "seconds"}. Resumes from `state_path` when
    it holds the state of the same arch/preset/config. `init_state`: weights every run starts from
    instead of a seeded initialisation (fine-tuning: training.adapt), which then is the epoch 0 that
    `keep_untrained` lets compete."""
    device = resolve_device(config.device)
    started = time.perf_counter()
    signature = {"arch": arch, "preset": preset, "config": asdict(config) | {"progress": None, "device": None}, "fine_tuned": init_state is not None,
                 "data": dataset.summary}
    state = {"signature": signature, "runs": [], "best": None, "current": None}
    state_path = Path(state_path) if state_path else None
    if state_path and state_path.exists():
        saved = torch.load(state_path, map_location="cpu", weights_only=False)
        if saved["signature"] == signature:
            state = saved

    model = build(arch, dataset.shape, preset=preset, **config.overrides)
    if not any(p.requires_grad for p in model.parameters()):  # a floor: nothing to train
        val = _val_loss(model, dataset, config, "cpu")
        return model.eval(), {"runs": [{"run": 0, "epochs": 0, "val_loss": val, "history": []}],
                              "best_run": 0, "best_val_loss": val, "seconds": time.perf_counter() - started}

    for run in range(len(state["runs"]), config.runs):
        if state["runs"] and config.budget_min and time.perf_counter() - started > 60.0 * config.budget_min:
            break  # the budget is spent: the runs done so far compete
        current = state["current"]
        torch.manual_seed(config.seed * 1000 + run)
        model = build(arch, dataset.shape, preset=preset, **config.overrides)
        if init_state is not None:
            model.load_state_dict(init_state)
        model = model.to(device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
        if current is None:
            current = {"epoch": 0, "best_val": float("inf"), "best_state": None, "bad_epochs": 0, "history": []}
            if config.keep_untrained:  # epoch 0 competes: for a floor-initialised model, that floor
                current["best_val"] = _val_loss(model, dataset, config, device)
                current["best_state"] = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
                current["history"].append({"epoch": 0, "lr": 0.0, "train_loss": None, "val_loss": current["best_val"]})
        else:  # resume this run where its last finished epoch left it
            model.load_state_dict(current["model"])
            optimizer.load_state_dict(current["optimizer"])
        current.setdefault("stopped", None)
        while current["epoch"] < config.epochs and current["bad_epochs"] < config.patience:
            if _over_budget(config, started, current, state["runs"]):
                current["stopped"] = "budget"
                break
            epoch = current["epoch"]
            epoch_started = time.perf_counter()
            for group in optimizer.param_groups:
                group["lr"] = config.lr * config.lr_decay**epoch
            train_loss = _train_epoch(model, optimizer, dataset, config, device, run, epoch)
            val = _val_loss(model, dataset, config, device)
            improved = val < current["best_val"]
            if improved:
                current["best_val"], current["bad_epochs"] = val, 0
                current["best_state"] = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
            else:
                current["bad_epochs"] += 1
            current["history"].append({"epoch": epoch + 1, "lr": config.lr * config.lr_decay**epoch,
                                       "train_loss": train_loss, "val_loss": val})
            if config.progress:
                tqdm.write(f"{arch} run {run + 1} epoch {epoch + 1}: train {train_loss:.4f} val {val:.4f}"
                           f"{' *' if improved else ''}", file=sys.stderr)  # stdout is the command's JSON
            current["epoch"] = epoch + 1
            current["last_epoch_s"] = time.perf_counter() - epoch_started
            current["model"], current["optimizer"] = model.state_dict(), optimizer.state_dict()
            state["current"] = current
            if state_path:
                _save_atomic(state, state_path)
        stopped = current["stopped"] or ("patience" if current["bad_epochs"] >= config.patience else "epochs")
        summary = {"run": run, "epochs": current["epoch"], "val_loss": current["best_val"], "stopped": stopped,
                   "history": current["history"]}
        state["runs"].append(summary)
        if state["best"] is None or current["best_val"] < state["best"]["val_loss"]:
            state["best"] = {"run": run, "val_loss": current["best_val"], "state": current["best_state"]}
        state["current"] = None
        if state_path:
            _save_atomic(state, state_path)

    model = build(arch, dataset.shape, preset=preset, **config.overrides)
    model.load_state_dict(state["best"]["state"])
    log = {"runs": state["runs"], "best_run": state["best"]["run"], "best_val_loss": state["best"]["val_loss"],
           "seconds": time.perf_counter() - started}
    return model.eval(), log


def train_model(arch: str, trials: list, spec: WindowSpec = WindowSpec(), preset: str = "compact",
                config: TrainConfig = TrainConfig(), data: DataConfig = DataConfig(),
                out_checkpoint: str | Path | None = None, source: str | None = None,
                eval_limit: int | None = None) -> Checkpoint:
    """Split and normalise `trials` (loaded by `data`, which the checkpoint records), train `arch`,
    evaluate on the test split (degrees, every paper horizon), and return (and save, when
    `out_checkpoint` is given) the Checkpoint export reads. `source` defaults to `data.describe()`."""
    dataset = build_dataset(trials, spec, data, source=data.describe() if source is None else source)
    state_path = Path(str(out_checkpoint) + ".state") if out_checkpoint else None
    model, log = fit(arch, dataset, preset, config, state_path)
    validation = against_floors(model, dataset, "val", limit=config.max_val_windows)
    test_metrics, _, _ = evaluate(model, dataset, "test", limit=eval_limit)
    test_floors = against_floors(model, dataset, "test", limit=eval_limit, model_metrics=test_metrics)  # reported, never used to choose
    checkpoint = Checkpoint(
        arch=arch, preset=preset, overrides=dict(config.overrides), schema=dataset.schema, spec=dataset.spec,
        normalizer=dataset.normalizer, state_dict=model.state_dict(),
        data_summary=dataset.summary | {"seed": config.seed, "runs": config.runs, "training": log},
        metrics={"test": test_metrics, "validation": validation, "test_against_floors": test_floors}, data=data,
    )
    if out_checkpoint:
        checkpoint.save(out_checkpoint)
        if state_path.exists():
            state_path.unlink()
    return checkpoint
