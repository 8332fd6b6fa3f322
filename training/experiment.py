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
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from kneecast.gait.windows import Segment, WindowSet, WindowSpec
from kneecast.training.data import DataConfig, Dataset, build_dataset, load_trials
from kneecast.training.evaluate import HORIZONS_MS, evaluate, horizon_steps, inference_time_ms, predict
from kneecast.training.train import TrainConfig, fit
from kneecast.training.zoo import ABLATIONS, ARCHITECTURES, FLOORS


@dataclass(frozen=True)
class ExperimentConfig:
    data: str = "synthetic"  # "synthetic" | a Camargo-layout directory | a recording file
    subjects: int = 2  # synthetic benchmark: subjects x minutes of every mode, fixed seed
    minutes: float = 2.0
    data_seed: int = 0
    spec: WindowSpec = WindowSpec(128, 64, 100)
    data_config: DataConfig = DataConfig(protocol="paper", train_stride=10, eval_stride=25)
    preset: str = "compact"
    archs: tuple[str, ...] = tuple(ARCHITECTURES)
    train: TrainConfig = TrainConfig(epochs=4, runs=1, max_train_windows=3200, max_val_windows=512)
    test_windows: int | None = 2000  # evenly spaced test windows evaluated (None: all)
    timing_runs: int = 200  # batch-1 forward passes timed per model
    threads: int | None = None  # torch intra-op threads (None: torch's default)
    plot_seconds: float = 1.5  # length of the predicted-vs-true stretch in the figure

    @classmethod
    def tiny(cls) -> "ExperimentConfig":
        """Seconds on 2 cores: for the test suite and a smoke check, not for conclusions."""
        return cls(subjects=1, minutes=0.1, spec=WindowSpec(32, 16, 100),
                   data_config=DataConfig(train_stride=20, eval_stride=50),
                   train=TrainConfig(epochs=1, max_train_windows=64, max_val_windows=64, progress=False),
                   test_windows=64, timing_runs=5, plot_seconds=0.5, threads=1)

    def with_(self, **changes) -> "ExperimentConfig":
        """A copy with top-level fields and the nested training/data fields named by CLI flags changed."""
        train = {k: changes.pop(k) for k in ("epochs", "runs", "max_train_windows", "lr") if k in changes}
        data = {k: changes.pop(k) for k in ("train_stride", "eval_stride") if k in changes}
        if "archs" in changes:
            changes["archs"] = tuple(changes["archs"])
        return replace(self, train=replace(self.train, **train), data_config=replace(self.data_config, **data), **changes)

    def reductions(self, dataset: Dataset) -> list[str]:
        """What this run does differently from the paper's experiment, in words."""
        out = []
        if self.preset != "paper":
            out.append(f"`{self.preset}` preset instead of the paper's sizes (d_model 512, 8 heads, 3+2 layers, d_ff 2048)")
        out.append("one model per architecture trained at pred_len 100 and evaluated at every horizon "
                   "(the paper trained one model per horizon)")
        t, d = self.train, self.data_config
        if t.runs < 10:
            out.append(f"{t.runs} run(s) per model instead of 10 (best by validation)")
        if t.epochs < 10:
            out.append(f"at most {t.epochs} epoch(s) instead of 10 (the learning rate halves every epoch, so the "
                       f"skipped epochs {t.epochs + 1}-10 would add {100 * sum(0.5**e for e in range(t.epochs, 10)) / sum(0.5**e for e in range(10)):.0f}% "
                       "of the paper's summed learning rate)")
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
        if self.data == "synthetic":
            out.append(f"synthetic gait (kneecast synth: {self.subjects} subjects x {self.minutes} min of every mode, "
                       f"seed {self.data_seed}) instead of the Camargo recordings")
        return out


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
    for h in HORIZONS_MS:
        step = horizon_steps(h, rate)
        if step <= dataset.spec.pred_len:
            out[str(h)] = {"pred": pred[:, step - 1].round(3).tolist(), "true": true[:, step - 1].round(3).tolist()}
    return out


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
    """Train and evaluate `config.archs` on `config.data`; write the report into `out_dir`."""
    from kneecast.training.report import write_report

    unknown = [a for a in config.archs if a not in ARCHITECTURES]
    if unknown:
        raise ValueError(f"unknown architecture(s) {unknown}; known: {', '.join(ARCHITECTURES)}")
    if config.threads:
        torch.set_num_threads(config.threads)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    trials = load_trials(config.data, config.subjects, config.minutes, config.data_seed)
    dataset = build_dataset(trials, config.spec, config.data_config, source=config.data)
    print(f"data: {dataset.summary}", flush=True)
    models = {arch: _run_model(arch, dataset, config, out) for arch in config.archs}
    results = {
        "config": json.loads(json.dumps(asdict(config), default=str)),
        "data": dataset.summary,
        "schema": dataset.schema.name,
        "reductions": config.reductions(dataset),
        "machine": {"threads": torch.get_num_threads(), "torch": torch.__version__,
                    "cpu": _cpu_name()},
        "wall_seconds_this_invocation": time.perf_counter() - started,
        "horizons_ms": [h for h in HORIZONS_MS if str(h) in next(iter(models.values()))["metrics"]["at"]],
        "floors": [a for a in config.archs if a in FLOORS],
        "ablations": [a for a in ABLATIONS if a in config.archs],
        "models": models,
    }
    write_report(results, out)
    return results


def _cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or "unknown"
