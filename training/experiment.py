"""The paper's comparison: every model of the zoo x every horizon, the ablation, figures and a JSON.

One model per architecture is trained at pred_len 100 and evaluated at every horizon (the paper
trained one model per horizon); that and the other reductions needed to fit 2 CPU cores are fields
of ExperimentConfig and are written into the report verbatim, so a reader knows exactly what ran.
Each finished model's results are stored as they complete (`models/<arch>.json`, training state in
`state/`), so an interrupted experiment re-run with the same arguments picks up where it stopped.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from kneecast.gait.windows import Segment, WindowSet
from kneecast.provenance import cpu_model, provenance
from kneecast.training.config import ExperimentConfig
from kneecast.training.data import Dataset, build_dataset, load_trials
from kneecast.training.evaluate import evaluate, fitting_horizons, horizon_steps, inference_time_ms, predict
from kneecast.training.train import fit
from kneecast.training.zoo import ABLATIONS, ARCHITECTURES, FLOORS


def _plot_series(model, dataset: Dataset, seconds: float) -> dict:
    """Forecasts along one contiguous test stretch: for each horizon, the step-h forecast placed at the
    time it predicts, beside the true angle (the paper's predicted-vs-true figure)."""
    rate = dataset.schema.sample_rate_hz
    segment = max(dataset.test.segments, key=lambda s: s.stop - s.start)
    frames = min(int(seconds * rate), segment.stop - segment.start - dataset.spec.span)
    stretch = Segment(segment.trial, segment.start, segment.start + dataset.spec.span + frames)
    windows = WindowSet(dataset.test.arrays, [stretch], dataset.schema.target_index, replace(dataset.spec, stride=5))
    pred, true = predict(model, windows)
    pred, true = dataset.to_degrees(pred), dataset.to_degrees(true)
    out = {}
    for h in fitting_horizons(dataset.spec.pred_len, rate):
        step = horizon_steps(h, rate)
        out[str(h)] = {"pred": pred[:, step - 1].round(3).tolist(), "true": true[:, step - 1].round(3).tolist()}
    return out


def _model_budget(config: ExperimentConfig, started: float, to_train: int) -> float:
    """Minutes the next model may train: an equal share of the experiment's budget left, less a tenth kept
    for evaluating it (0, no limit, when the experiment has none)."""
    if not config.budget_min:
        return 0.0
    left = config.budget_min - (time.perf_counter() - started) / 60.0
    return max(0.9 * left / max(to_train, 1), 0.05)


def _run_model(arch: str, dataset: Dataset, config: ExperimentConfig, out: Path) -> dict:
    result_path = out / "models" / f"{arch}.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    print(f"== {arch}", flush=True)
    (out / "state").mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    model, log = fit(arch, dataset, config.preset, config.train, out / "state" / f"{arch}.state")
    train_seconds = time.perf_counter() - started
    metrics, _, _ = evaluate(model, dataset, "test", limit=config.test_windows)
    result = {
        "arch": arch,
        "params": sum(p.numel() for p in model.parameters()),
        "config": json.loads(json.dumps(asdict(model.config), default=str)),
        "training": log,
        "train_seconds": train_seconds,
        "metrics": metrics,
        "inference": inference_time_ms(model, dataset.spec.seq_len, dataset.schema.n_channels, runs=config.timing_runs),
        "plot": _plot_series(model, dataset, config.plot_seconds),
    }
    result_path.parent.mkdir(parents=True, exist_ok=True)
    result_path.write_text(json.dumps(result))
    (out / "state" / f"{arch}.state").unlink(missing_ok=True)
    a = metrics["at"]
    print(f"   {arch}: {train_seconds:.0f} s, MAE at 1/20/60/100 ms: "
          + " / ".join(f"{a[h]['mae']:.2f}" for h in ("1", "20", "60", "100") if h in a), flush=True)
    return result


def run_experiment(config: ExperimentConfig, out_dir: str | Path) -> dict:
    """Train and evaluate `config.archs` on `config.data_config`'s data; write the report into `out_dir`."""
    from kneecast.training.report import write_report

    unknown = [a for a in config.archs if a not in ARCHITECTURES]
    if unknown:
        raise ValueError(f"unknown architecture(s) {unknown}; known: {', '.join(ARCHITECTURES)}")
    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    trials = load_trials(config.data_config)
    dataset = build_dataset(trials, config.spec, config.data_config, source=config.data_config.describe())
    print(f"data: {dataset.summary}", flush=True)
    models = {}
    for arch in config.archs:
        to_train = sum(1 for a in config.archs if a not in FLOORS and a not in models)
        budget = _model_budget(config, started, to_train)
        models[arch] = _run_model(arch, dataset, replace(config, train=replace(config.train, budget_min=budget)), out)
    results = {
        "provenance": provenance(),
        "config": json.loads(json.dumps(asdict(config), default=str)),
        "data": dataset.summary,
        "schema": dataset.schema.name,
        "reductions": config.reductions(dataset),
        "machine": {"threads": torch.get_num_threads(), "torch": torch.__version__,
                    "cpu": cpu_model()},
        "wall_seconds_this_invocation": time.perf_counter() - started,
        "horizons_ms": fitting_horizons(dataset.spec.pred_len, dataset.schema.sample_rate_hz),
        "floors": [a for a in config.archs if a in FLOORS],
        "ablations": [a for a in ABLATIONS if a in config.archs],
        "models": models,
    }
    write_report(results, out)
    return results

