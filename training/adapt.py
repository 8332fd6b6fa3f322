"""`kneecast adapt`: a served model fine-tuned on one new wearer's short recording, published only if it helps.

Why: a model trained on other people is several times less accurate on a new wearer than on its own
training people, and an exoskeleton is fitted to one person at a time. A version folder holds the
checkpoint it was exported from (export/artifact.py), so adaptation starts from the served weights.

The wearer's trials, in the order given, form one timeline, split in time (no window crosses a cut):

    | adapt: the first `seconds`                 | held out: the rest                          |
    | fit (1 - stop_frac)    | stop (stop_frac)  | calibrate (first half) | score (second half) |

- fit trains every weight from the base's at a low rate (AdaptConfig), the base normaliser kept so
  the adapted model reads the same raw units; stop ends training (the base competes as epoch 0, so
  training never ends worse than the base there);
- the decision: the base's, the adapted model's and both floors' MAE per reported horizon on the whole
  held-out part (at most SCORED_WINDOWS evenly spaced windows of it), which no training step saw; the adapted version is written only if it is no worse
  than the base at every horizon (`force` overrides, and the manifest records it);
- the forecast intervals are recalibrated on the held-out part's first half and scored on its second.

Public API: adapt(base, trials, AdaptConfig) -> Adaptation; publish(adaptation, out, ...) -> manifest.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from kneecast.gait.windows import Segment, WindowSet
from kneecast.manifest import sha256_of
from kneecast.training.checkpoint import Checkpoint
from kneecast.training.config import AdaptConfig
from kneecast.training.data import Dataset
from kneecast.training.evaluate import WORSE_TOLERANCE_DEG, evaluate, fitting_horizons
from kneecast.training.train import fit
from kneecast.training.zoo import FLOORS, build

MIN_SCORED_WINDOWS = 256  # the export's parity check needs this many on the held-out part's second half
SCORED_WINDOWS = 4096  # the held-out MAE is taken on at most this many evenly spaced windows (every 1-20 ms of a minute)


@dataclass
class Adaptation:
    """One wearer's adaptation: the adapted checkpoint, its windows (raw units, for the export) and the
    held-out MAE per reported horizon of each model."""

    base: Checkpoint
    adapted: Checkpoint
    subject: str
    seconds: dict[str, float]  # adapt, held_out
    mae: dict[str, dict[str, float]]  # "base", "adapted", floors -> {horizon ms: deg}
    training: dict  # fit's log
    improved_on_stop: bool  # an epoch beat the base on the stop part (else the base's weights came back)
    windows: dict[str, tuple[np.ndarray, np.ndarray]] = field(repr=False, default_factory=dict)

    @property
    def worse_at(self) -> list[str]:
        """Horizons where the adapted model's held-out MAE exceeds the base's past float noise (at step 1
        an anchored model is persistence, before and after)."""
        return [h for h, v in self.mae["adapted"].items() if v > self.mae["base"][h] + WORSE_TOLERANCE_DEG]

    def table(self) -> str:
        names = list(self.mae)
        lines = [f"held-out MAE (deg) of wearer {self.subject}: adapted on {self.seconds['adapt']:.1f} s, "
                 f"scored on the next {self.seconds['held_out']:.1f} s",
                 f"{'horizon':>8}" + "".join(f"{n:>19}" for n in names) + f"{'change':>9}"]
        for h in self.mae["base"]:
            change = self.mae["adapted"][h] / self.mae["base"][h] - 1.0 if self.mae["base"][h] else 0.0
            lines.append(f"{h + ' ms':>8}" + "".join(f"{self.mae[n][h]:19.3f}" for n in names) + f"{change:+9.1%}")
        return "\n".join(lines)


def cut_timeline(lengths: list[int], cuts: list[int]) -> list[list[Segment]]:
    """The trials of `lengths` frames as one timeline, cut at the frame positions `cuts` (ascending):
    the segments of each of the len(cuts) + 1 consecutive parts."""
    bounds = [0, *cuts, sum(lengths)]
    parts: list[list[Segment]] = [[] for _ in range(len(bounds) - 1)]
    offset = 0
    for trial, n in enumerate(lengths):
        for part, (lo, hi) in enumerate(zip(bounds, bounds[1:])):
            start, stop = max(lo, offset), min(hi, offset + n)
            if stop > start:
                parts[part].append(Segment(trial, start - offset, stop - offset))
        offset += n
    return parts


def wearer(trials: list, subject: str | None) -> tuple[str, list]:
    """The one person a recording adapts to: `subject`, or the only one in it."""
    subjects = sorted({t.subject for t in trials})
    if subject is None:
        if len(subjects) > 1:
            raise ValueError(f"the recording holds {len(subjects)} people ({', '.join(subjects)}): choose one with --subject")
        subject = subjects[0]
    chosen = [t for t in trials if t.subject == subject]
    if not chosen:
        raise ValueError(f"subject {subject!r} is not in the recording ({', '.join(subjects)})")
    return subject, chosen


def adapt(base: Checkpoint, trials: list, config: AdaptConfig = AdaptConfig(), subject: str | None = None) -> Adaptation:
    """Fine-tune `base` on `subject`'s trials (gait.recording.Trial, already preprocessed as the base's
    manifest says) and score it against the base and both floors on the held-out part."""
    subject, trials = wearer(trials, subject)
    if trials[0].schema.names != base.schema.names:
        raise ValueError(f"the recording has channels {trials[0].schema.names}; the base model reads {base.schema.names}")
    rate, spec = base.schema.sample_rate_hz, base.spec
    lengths = [len(t.data) for t in trials]
    total = sum(lengths)
    adapt_frames = int(round(config.seconds * rate))
    held_out = total - adapt_frames
    need = 2 * (spec.span + MIN_SCORED_WINDOWS - 1)
    if held_out < need:
        raise ValueError(f"wearer {subject}: {total / rate:.1f} s recorded; adapting on {config.seconds:g} s leaves "
                         f"{max(held_out, 0) / rate:.1f} s to decide on, and at least {need / rate:.1f} s are needed "
                         f"(lower --seconds or record longer)")
    fit_end = int(round(adapt_frames * (1.0 - config.stop_frac)))
    parts = cut_timeline(lengths, [fit_end, adapt_frames, adapt_frames + held_out // 2])
    fit_part, stop_part, calibrate_part, score_part = parts
    arrays = [base.normalizer.apply(t.data) for t in trials]
    one = replace(spec, stride=1)
    sets = [WindowSet(arrays, segments, base.schema.target_index, one) for segments in parts]
    names = ("fit", "stop", "calibrate", "score")
    for name, windows in zip(names, sets):
        if len(windows) == 0:
            raise ValueError(f"wearer {subject}: the {name} part holds no whole window of {spec.span} frames "
                             f"(trials of {lengths} frames; --seconds {config.seconds:g})")
    held = WindowSet(arrays, calibrate_part + score_part, base.schema.target_index, one)
    summary = {"source": f"adaptation of {base.arch} to wearer {subject}", "protocol": "adapt", "subjects": [subject],
               "held_out": None, "windows": {n: len(w) for n, w in zip(names, sets)}, "seed": config.seed,
               "trials": len(trials), "trials_used": [t.name for t in trials],
               "frames": {"adapt": adapt_frames, "held_out": held_out}}
    dataset = Dataset(base.schema, one, base.normalizer, sets[0], sets[1], held, summary)

    model, log = fit(base.arch, dataset, base.preset, replace(config.train_config(), overrides=dict(base.overrides)),
                     init_state=base.state_dict)
    history = log["runs"][log["best_run"]]["history"]
    improved = min(history, key=lambda e: e["val_loss"])["epoch"] > 0
    horizons = fitting_horizons(spec.pred_len, rate)
    rows = {"base": base.build_model(), "adapted": model, **{f: build(f, dataset.shape) for f in FLOORS}}
    scored = {name: evaluate(module, dataset, "test", horizons_ms=horizons, limit=SCORED_WINDOWS)[0] for name, module in rows.items()}
    mae = {name: {h: m["mae"] for h, m in metrics["at"].items()} for name, metrics in scored.items()}
    adapted = Checkpoint(arch=base.arch, preset=base.preset, overrides=dict(base.overrides), schema=base.schema, spec=spec,
                         normalizer=base.normalizer, state_dict=model.state_dict(),
                         data_summary=summary | {"training": log}, metrics={"test": scored["adapted"]}, data=base.data)
    from kneecast.export.artifact import raw_windows

    raw = {name: raw_windows(windows, base.normalizer, base.schema.target_index, 1024) for name, windows in (("fit", sets[0]), ("calibrate", sets[2]), ("score", sets[3]))}
    return Adaptation(base, adapted, subject, {"adapt": adapt_frames / rate, "held_out": held_out / rate}, mae, log, improved, raw)


def recording_files(paths: list[Path]) -> list[dict]:
    """Every file of the recording (a folder's, recursively) with its size and sha256: what adaptation read."""
    out = []
    for p in paths:
        files = [p] if p.is_file() else sorted(f for f in p.rglob("*") if f.is_file())
        out += [{"path": p.name if f == p else f"{p.name}/{f.relative_to(p).as_posix()}", "bytes": f.stat().st_size,
                 "sha256": sha256_of(f)} for f in files]
    return out


def publish(adaptation: Adaptation, out: str | Path, *, base_manifest, recording: list[Path], name: str | None = None,
            force: bool = False, command: str = "") -> dict:
    """Export the adapted checkpoint into `out` (models/<name>/<version>/) with the base's preprocessing,
    intervals recalibrated on the wearer and an `adaptation` block; returns the manifest. Raises
    ValueError, writing nothing, when it is worse than the base at some horizon and not `force`d."""
    from kneecast.export.artifact import ExportWindows, export_checkpoint

    worse = adaptation.worse_at
    if worse and not force:
        raise ValueError(f"the adapted model is worse than the base at {', '.join(h + ' ms' for h in worse)} on the held-out "
                         f"part; nothing written (--force publishes it anyway, and the manifest records that)")
    out = Path(out)
    name = name or out.parent.name
    score_x, score_y = adaptation.windows["score"]
    calib_x, calib_y = adaptation.windows["calibrate"]
    windows = ExportWindows(score_x, score_y, adaptation.windows["fit"][0][:256], "score", calib_x, calib_y,
                            [adaptation.subject], val_split="wearer")
    block = {
        "base": {"name": base_manifest.name, "version": base_manifest.version, "fp32_sha256": base_manifest.files["fp32"].sha256},
        "recording": {"files": recording_files([Path(p) for p in recording]),
                      "subject": adaptation.subject, "adapt_s": round(adaptation.seconds["adapt"], 3),
                      "held_out_s": round(adaptation.seconds["held_out"], 3),
                      "windows": adaptation.adapted.data_summary["windows"]},
        "base_mae": adaptation.mae["base"], "adapted_mae": adaptation.mae["adapted"],
        "floors_mae": {f: adaptation.mae[f] for f in FLOORS}, "forced": bool(worse and force),
    }
    return export_checkpoint(adaptation.adapted, out, windows, name=name, recipe={"command": command} if command else None,
                             preprocessing=base_manifest.preprocessing or None, adaptation=block)
