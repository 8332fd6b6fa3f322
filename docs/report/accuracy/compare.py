"""Zoo models and both floors, several seeds, paper protocol or held-out people, MAE and RMSE at forecast
step h (1, 10, 20, 40, 60, 80, 100 ms), with the spread across seeds and folds.

Untouched test people: `--test-people A,B,C --val-people D,E,F` trains on everyone else, validates
(early stopping, best epoch) on D, E, F, and scores `--score val` (design: choosing a variant or a
recipe) or `--score test` (the final run, once, after every choice is made). `--held-out` instead
makes one fold per person (validation from the tails of the training trials).

Each (fold, arch, seed) result is stored as it completes (`runs/*.json`) under a key of the code
(the source of kneecast.gait, .training and this script) and every argument that shapes a run, so
a re-run with the same code and arguments resumes, and a change to either trains afresh.

    python docs/report/accuracy/compare.py --data synthetic --archs focalgatednet-anchored-slope,... \
        --seeds 0,1,2 --lr 1e-3 --out docs/report/accuracy/synthetic
    python docs/report/accuracy/compare.py --data ../shared/data/real/biomechzoo --protocol loso \
        --held-out HC030,HC038,HC044 ...
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from kneecast.gait.windows import WindowSpec
from kneecast.training.config import DataConfig
from kneecast.training.data import build_dataset, load_trials
from kneecast.training.evaluate import evaluate
from kneecast.training.train import TrainConfig, fit
from kneecast.training.zoo import FLOORS

HORIZONS = (1, 10, 20, 40, 60, 80, 100)
TABLE_HORIZONS = (1, 10, 20, 40, 60, 80, 100)


def load(data: DataConfig, envelope: bool, knee_only: bool = False) -> list:
    """The trials `data` names (training.data.load_trials: C3D folders go to gait/c3d.py), with the EMG
    envelope applied offline when asked. `knee_only`, the sensor ablation: every channel but the knee is
    zeroed, so the same architecture sees the knee alone and the difference is what the sensors add."""
    trials = load_trials(data)
    if envelope:
        from kneecast.gait.transforms import emg_envelope, transform_trial

        schema = trials[0].schema
        specs = emg_envelope([c.name for c in schema.by_group("emg")], schema.sample_rate_hz)
        trials = [transform_trial(t, specs) for t in trials]
    if knee_only:
        for trial in trials:
            others = [i for i in range(trial.data.shape[1]) if i != trial.schema.target_index]
            trial.data[:, others] = 0.0
    return trials


# The arguments that do not change what a run computes (where it goes, how tables are drawn).
NOT_IN_KEY = ("out", "tables_only", "archs", "seeds", "paired_seeds", "threads", "held_out")


REPOSITORY = Path(__file__).resolve().parents[3]
CODE = ("gait", "training", "docs/report/accuracy/compare.py")  # what computes a run, relative to the checkout


def code_provenance(key: str) -> dict:
    """The provenance of the code the runs use, taken when they start: the commit, "-dirty" only when the
    files that compute a run differ from it (work elsewhere in the tree does not change a figure), and
    the run key that names the stored runs."""
    from kneecast.provenance import git_commit, provenance

    return provenance() | {"commit": git_commit(paths=CODE), "code_key": key}


def run_key(args) -> str:
    """What a stored run depends on: the source of the CODE paths that train and score it, and its arguments."""
    digest = hashlib.sha256()
    for path in map(REPOSITORY.joinpath, CODE):
        for source in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            digest.update(source.read_bytes())
    config = {k: v for k, v in sorted(vars(args).items()) if k not in NOT_IN_KEY}
    digest.update(json.dumps(config, sort_keys=True, default=str).encode())
    return digest.hexdigest()[:12]


def run_path(out: Path, fold, arch: str, seed: int, key: str) -> Path:
    return out / "runs" / f"{fold or 'paper'}-{arch}-{seed}-{key}.json"


def run_one(arch, dataset, args, seed, path: Path) -> dict:
    if path.exists():
        return json.loads(path.read_text())
    overrides = {} if arch in FLOORS else dict(args.override)
    config = TrainConfig(epochs=args.epochs, lr=args.lr, lr_decay=0.5, patience=3, budget_min=0, seed=seed, max_train_windows=args.max_train_windows,
                         max_val_windows=512, progress=False, overrides=overrides,
                         keep_untrained=args.keep_untrained)
    started, cpu_started = time.perf_counter(), time.process_time()
    model, log = fit(arch, dataset, "compact", config)
    metrics, _, _ = evaluate(model, dataset, args.score, horizons_ms=HORIZONS, limit=args.test_windows or None)
    # wall-clock depends on the other jobs on the cores; CPU time is what the run would take on an idle core
    result = {"arch": arch, "seed": seed, "seconds": time.perf_counter() - started,
              "cpu_seconds": time.process_time() - cpu_started, "at": metrics["at"],
              "val_loss": log["best_val_loss"], "epochs": log["runs"][0]["epochs"]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result))
    a = result["at"]
    print(f"  {arch} seed {seed}: {result['seconds']:.0f} s ({result['cpu_seconds']:.0f} s CPU), MAE at 1/20/60/100: "
          + " / ".join(f"{a[h]['mae']:.3f}" for h in ("1", "20", "60", "100")), flush=True)
    return result


def summarise(runs: list[dict], archs: list[str]) -> dict:
    """Per arch and horizon: mean MAE/RMSE over every (fold, seed), the std across seeds (the mean over
    folds of each seed, then std of those), and the std across folds (mean over seeds, then std)."""
    out = {}
    for arch in archs:
        mine = [r for r in runs if r["arch"] == arch]
        out[arch] = {}
        for h in map(str, HORIZONS):
            mae = np.array([r["at"][h]["mae"] for r in mine])
            rmse = np.array([r["at"][h]["rmse"] for r in mine])
            seeds = sorted({r["seed"] for r in mine})
            folds = sorted({r["fold"] for r in mine})
            per_seed = [np.mean([r["at"][h]["mae"] for r in mine if r["seed"] == s]) for s in seeds]
            per_fold = [np.mean([r["at"][h]["mae"] for r in mine if r["fold"] == f]) for f in folds]
            out[arch][h] = {"mae": float(mae.mean()), "rmse": float(rmse.mean()),
                            "mae_seed_std": float(np.std(per_seed)), "mae_fold_std": float(np.std(per_fold)),
                            "mae_per_seed": {str(s): float(v) for s, v in zip(seeds, per_seed)}, "n": len(mine)}
    return out


def table(summary: dict, metric: str = "mae") -> str:
    head = "| Model | " + " | ".join(f"{h} ms" for h in TABLE_HORIZONS) + " |"
    lines = [head, "|---|" + "---:|" * len(TABLE_HORIZONS)]
    best = {h: min(s[str(h)][metric] for s in summary.values()) for h in TABLE_HORIZONS}
    most = max(s[str(TABLE_HORIZONS[0])]["n"] for s in summary.values())
    for arch, s in summary.items():
        cells = []
        for h in TABLE_HORIZONS:
            v = s[str(h)]
            cell = f"{v[metric]:.3f}"
            if metric == "mae" and v["n"] > 1 and (v["mae_seed_std"] > 0 or v["mae_fold_std"] > 0):
                cell += f" ±{max(v['mae_seed_std'], v['mae_fold_std']):.3f}"
            cells.append(f"**{cell}**" if v[metric] == best[h] else cell)
        runs = s[str(TABLE_HORIZONS[0])]["n"]
        fewer = f" ({runs} of {most} runs)" if arch not in FLOORS and runs < most else ""  # a partial row says so
        lines.append(f"| {arch}{' (floor)' if arch in FLOORS else ''}{fewer} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def train_all(args, out: Path, archs: list[str], folds: list, seeds: list[int]) -> tuple[list[dict], list[dict]]:
    """Every (fold, arch, seed) run, resumed from `out/runs/` where stored; also each fold's data summary."""
    base = DataConfig(data=(args.data,), format=args.format, train_stride=args.train_stride, eval_stride=args.eval_stride,
                      minutes=args.synthetic_minutes)
    trials = load(base, args.envelope, args.knee_only)
    runs, summaries, key = [], [], run_key(args)
    for i, fold in enumerate(folds):
        data = replace(base, protocol=args.protocol, subject=fold, val_subjects=args.val_people or None)
        dataset = build_dataset(trials, WindowSpec(128, 64, 100), data, source=args.data)
        summaries.append(dataset.summary)
        print(f"fold {fold}: {dataset.summary['windows']}", flush=True)
        for arch in archs:
            for seed in run_seeds(arch, i, seeds, args.paired_seeds):
                result = run_one(arch, dataset, args, seed, run_path(out, fold, arch, seed, key))
                runs.append(result | {"fold": fold or "paper"})
    return runs, summaries


def run_seeds(arch: str, fold_index: int, seeds: list[int], paired: bool) -> list[int]:
    if arch in FLOORS:
        return [0]
    return [seeds[fold_index % len(seeds)]] if paired else seeds


def stored_runs(out: Path, archs: list[str], folds: list, seeds: list[int], paired: bool, key: str) -> list[dict]:
    """The runs already in `out/runs/` (no data loaded, nothing trained): the tables of what has run so far."""
    runs = []
    for i, fold in enumerate(folds):
        for arch in archs:
            for seed in run_seeds(arch, i, seeds, paired):
                path = run_path(out, fold, arch, seed, key)
                if path.exists():
                    runs.append(json.loads(path.read_text()) | {"fold": fold or "paper"})
    return runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="synthetic")
    p.add_argument("--synthetic-minutes", type=float, default=DataConfig().minutes,
                   help="synthetic: minutes of every mode per subject (the benchmark's default)")
    p.add_argument("--format", help="the recordings' format: a FORMAT.json or a bundled name (biomechzoo, uci_lowerlimb)")
    p.add_argument("--protocol", default="paper", choices=("paper", "loso"))
    p.add_argument("--held-out", default="", help="loso: comma-separated subjects held out, one fold each")
    p.add_argument("--test-people", default="", help="loso: comma-separated test people, held out together in one fold")
    p.add_argument("--val-people", default="", help="loso: comma-separated validation people, never trained on")
    p.add_argument("--score", default="test", choices=("val", "test"),
                   help="the split scored: val for design choices, test once for the final figures")
    p.add_argument("--archs", required=True)
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--paired-seeds", action="store_true", help="loso: fold i trains with seed i only (one run per fold)")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--max-train-windows", type=int, default=3200)
    # Strides prime to a held slow channel's period (10 frames for a 100 Hz knee, 20 for 50 Hz): a stride of 10
    # would see every window at one phase of the hold, and score (or train) only that phase.
    p.add_argument("--train-stride", type=int, default=1)
    p.add_argument("--eval-stride", type=int, default=3)
    p.add_argument("--test-windows", type=int, default=0, help="evenly spaced windows scored (0: all)")
    p.add_argument("--envelope", action="store_true", help="EMG band-pass, rectify, low-pass first (gait/transforms.py)")
    p.add_argument("--knee-only", action="store_true", help="sensor ablation: every channel but the knee zeroed")
    p.add_argument("--keep-untrained", action="store_true", help="model selection includes epoch 0 (the untrained model)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--override", action="append", default=[], type=lambda kv: (kv.split("=")[0], json.loads(kv.split("=")[1])),
                   help="model config field=JSON value for the learned models, e.g. ramp=false (repeatable)")
    p.add_argument("--tables-only", action="store_true", help="train nothing: the tables of the runs stored in --out")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    started = time.perf_counter()
    origin = code_provenance(run_key(args))
    archs, seeds = args.archs.split(","), [int(s) for s in args.seeds.split(",")]
    if args.protocol == "loso" and bool(args.held_out) == bool(args.test_people):
        p.error("loso: give --held-out (one fold per person) or --test-people (one fold), not both")
    folds = ([args.test_people] if args.test_people else args.held_out.split(",")) if args.protocol == "loso" else [None]
    if args.tables_only:
        previous = out / "summary.json"  # keep the data summaries a training invocation wrote
        runs = stored_runs(out, archs, folds, seeds, args.paired_seeds, run_key(args))
        summaries = json.loads(previous.read_text())["data"] if previous.exists() else []
        archs = [a for a in archs if any(r["arch"] == a for r in runs)]
    else:
        runs, summaries = train_all(args, out, archs, folds, seeds)
    summary = summarise(runs, archs)
    cpu = [r["cpu_seconds"] for r in runs if "cpu_seconds" in r]
    (out / "summary.json").write_text(json.dumps({"provenance": origin, "args": vars(args), "data": summaries,
                                                  "summary": summary}, indent=1))
    spread = "seeds" if args.protocol == "paper" else "seeds or held-out subjects, whichever is larger"
    people = (f" (test people: {args.test_people}; validation people: {args.val_people or 'tails of training trials'})"
              if args.test_people else f" (held out: {args.held_out})" if args.protocol == "loso" else "")
    scored = "the validation split (design)" if args.score == "val" else "the test split"
    report = [f"# {args.data}, protocol {args.protocol}{people}", "", f"Scored on {scored}.", "",
              f"Seeds {args.seeds}; {args.epochs} epochs x {args.max_train_windows} windows, lr {args.lr} halved per epoch; "
              f"train stride {args.train_stride}, eval stride {args.eval_stride}, {args.test_windows or 'all'} scored windows"
              f"{'; EMG envelope' if args.envelope else ''}{'; knee alone (every other channel zeroed)' if args.knee_only else ''}. Generated by `compare.py` in "
              f"{(time.perf_counter() - started) / 60:.1f} min (this invocation); the {len(runs)} runs took "
              f"{sum(r['seconds'] for r in runs) / 60:.1f} min of wall-clock one after another"
              + (f", {sum(cpu) / 60:.1f} min of CPU ({len(cpu)} runs timed)" if cpu else "") + ".", "",
              f"## MAE (deg) at step h, mean ± std across {spread}", "", table(summary), "",
              "## RMSE (deg) at step h", "", table(summary, "rmse"), ""]
    (out / "report.md").write_text("\n".join(report))
    print("\n".join(report))


if __name__ == "__main__":
    main()
