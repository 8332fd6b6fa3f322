"""Do the intervals hold on a wearer the calibration people do not stand for? One question, one script.

A stream of a person the model never saw is forecast window by window (stride 10, as a session's
default), and each forecast's interval is scored when its truth arrives, three ways side by side:

- `static`: the manifest's split-conformal half widths, as `/predict` returns them;
- `tracker`: what a streaming session runs (service/live_accuracy.py, the same class): online quantile
  tracking from the manifest's half widths, the proportional part of conformal PID control;
- `aci`: adaptive conformal inference (Gibbs & Candes 2021), the alternative measured against it:
  alpha <- alpha + gamma (alpha_target - miss), the half width the (1 - alpha) quantile of the
  session's last WINDOW scored errors (the manifest's half width until it has them), infinite when
  alpha drops to 0 or below.

Each rule is scored as the service scores: a forecast sent with the half widths of that moment, scored
when the frame `seq + k` arrives (updates lag by the horizon, as live). Per horizon it reports the
coverage of the whole stream and of every 60 s stretch (sliding by 1 s; the worst and the share within
target +/- 3 points), and the mean width.

Scenarios: `synthetic` (the bundled synthetic model; a synthetic person of another seed walking every
mode in turn: a new person and mode changes), `biomechzoo` (the real-data model's three test people,
trials one after another as one session with a gap between them; 25 s in all, so no 60 s stretch) and
`biomechzoo-validation` (its validation people, the same way). Each scenario also reports the
session's degraded-forecast checks (service/degradation.py): the running error's highest ratio and
the notices a session with `notices` would have been sent, `error` and `flat`.
Usage: python -m kneecast.training.interval_shift --out docs/results/accuracy/interval-shift.json
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections import deque
from pathlib import Path

import numpy as np

from kneecast import provenance
from kneecast.clients.closed_loop import model_frames, offline_forecaster
from kneecast.gait.recording import Trial
from kneecast.service.degradation import ERROR_S, FLAT_S, FlatChannels, RunningError
from kneecast.service.live_accuracy import LiveAccuracy

HORIZONS_MS = (1, 20, 40, 60, 80, 100)
COVERAGE = 0.9
STRIDE = 10  # frames between forecasts: a session's default
CHUNK = 10  # frames per message
STRETCH_S = 60.0
SLIDE_S = 1.0
ACI_GAMMA = 0.005  # Gibbs & Candes's choice for their experiments
ACI_WINDOW = 1000  # the scored errors ACI takes its quantile over, per horizon


class AdaptiveConformal:
    """ACI per horizon, scored the way LiveAccuracy scores: half widths [h] sent with each forecast,
    updated when its truth arrives."""

    def __init__(self, half_widths: np.ndarray, coverage: float):
        self.target = 1.0 - coverage
        self.alpha = np.full(len(half_widths), self.target)
        self.start = np.asarray(half_widths, np.float64)
        self.errors = deque(maxlen=ACI_WINDOW)

    @property
    def half(self) -> np.ndarray:
        if len(self.errors) < ACI_WINDOW // 10:
            return self.start.copy()
        history = np.array(self.errors)  # [n, h]
        level = np.clip(1.0 - self.alpha, 0.0, 1.0)
        q = np.array([np.quantile(history[:, i], level[i]) for i in range(history.shape[1])])
        return np.where(self.alpha <= 0, np.inf, q)

    def update(self, error: np.ndarray, missed: np.ndarray) -> None:
        self.alpha = self.alpha + ACI_GAMMA * (self.target - missed)
        self.errors.append(error)


def replay(trials: list[tuple[np.ndarray, np.ndarray, np.ndarray]], knee: int, steps: list[int], half: np.ndarray) -> dict:
    """Stream (frames in the model's channel order, window ends, forecasts) trial after trial as one session (a 1 s gap between
    trials); per rule: for each scored forecast its seq, misses [h] and half widths sent [h]; and the
    session's degraded-forecast checks: the running error's highest ratio and the notices raised."""
    tracker = LiveAccuracy(steps, [COVERAGE], half[None, :], CHUNK)
    running = RunningError(half, round(ERROR_S * 1000 / STRIDE))
    flat = FlatChannels(trials[0][0].shape[1], round(FLAT_S * 1000))
    ratios, episodes, flat_episodes = [], 0, 0
    aci = AdaptiveConformal(half, COVERAGE)
    sent = {}  # seq -> the half widths [h] ACI and the tracker sent it with
    rows = {rule: {"seq": [], "missed": [], "half": []} for rule in ("static", "tracker", "aci")}
    offset, k = 0, np.asarray(steps) - 1
    for data, ends, forecast in trials:
        pending = dict(zip(ends.tolist(), forecast[:, k]))
        for first in range(0, len(data), CHUNK):
            block = data[first : first + CHUNK]
            flat_episodes += len(flat.frames(block)[0])
            scored = tracker.frames(offset + first, block[:, knee])
            if scored is not None:
                episodes += running.scored(scored.abs_error_deg) == "forecast_degraded"
                ratios.append(running.ratio or 0.0)
            for seq, error in zip(scored.seq, scored.abs_error_deg) if scored else ():
                aci_half, tracker_half = sent.pop(seq)
                for rule, h in (("static", half), ("tracker", tracker_half), ("aci", aci_half)):
                    rows[rule]["seq"].append(seq)
                    rows[rule]["missed"].append(error > h)
                    rows[rule]["half"].append(h)
                aci.update(error, error > aci_half)
            for end in range(first, first + len(block)):
                if end in pending:
                    tracker.forecast(offset + end, pending[end])
                    sent[offset + end] = (aci.half, tracker.half[0].copy())
        offset += len(data) + 1000
    out = {rule: {key: np.array(v) for key, v in r.items()} for rule, r in rows.items()}
    return out, {"max_ratio": round(max(ratios), 3), "degraded_notices": int(episodes), "flat_notices": flat_episodes}


def summary(rows: dict, sample_rate_hz: float) -> dict:
    """Per horizon: coverage of the whole stream, of every 60 s stretch, and the mean finite width."""
    seq, missed, half = rows["seq"], rows["missed"].astype(np.float64), rows["half"]
    out = {"forecasts": int(len(seq)), "coverage": {}, "width_deg": {}, "infinite_share": {}, "stretches": None}
    t = (seq - seq[0]) / sample_rate_hz
    span = STRETCH_S if t[-1] >= STRETCH_S else None
    if span:
        starts = np.arange(0.0, t[-1] - span + 1e-9, SLIDE_S)
        lo, hi = np.searchsorted(t, starts), np.searchsorted(t, starts + span)
        out["stretches"] = {"seconds": span, "slide_s": SLIDE_S, "count": int(len(starts)), "worst": {}, "within_3_points": {}}
    for i, h in enumerate(HORIZONS_MS):
        key = str(h)
        out["coverage"][key] = round(1.0 - float(missed[:, i].mean()), 4)
        finite = np.isfinite(half[:, i])
        out["width_deg"][key] = round(2.0 * float(half[finite, i].mean()), 4)
        out["infinite_share"][key] = round(1.0 - float(finite.mean()), 4)
        if span:
            cum = np.concatenate([[0.0], np.cumsum(missed[:, i])])
            cover = 1.0 - (cum[hi] - cum[lo]) / np.maximum(hi - lo, 1)
            worst = cover[np.argmax(np.abs(cover - COVERAGE))]
            out["stretches"]["worst"][key] = round(float(worst), 4)
            out["stretches"]["within_3_points"][key] = round(float(np.mean(np.abs(cover - COVERAGE) <= 0.03)), 4)
    return out


def synthetic_trials(minutes_per_mode: float, seed: int) -> list[Trial]:
    """A synthetic person of another seed: the generator names people by index, so the name says the seed."""
    from dataclasses import replace

    from kneecast.gait.synth import generate_trials

    return [replace(t, subject=f"{t.subject} of seed {seed}") for t in generate_trials(subjects=1, minutes=minutes_per_mode, seed=seed)]


def biomechzoo_trials(data: Path, manifest: dict, people: list[str]) -> list[Trial]:
    from kneecast.training.config import DataConfig
    from kneecast.training.data import load_trials

    with warnings.catch_warnings():  # the files the format skips (static trials, loose electrodes), listed at export
        warnings.simplefilter("ignore", UserWarning)
        trials = load_trials(DataConfig(data=(str(data),), format="biomechzoo", schema=manifest["channel_schema"]))  # raw, as streamed
    return [t for t in trials if t.subject in people]


def scenario(name: str, model_dir: Path, trials: list[Trial], what: str) -> dict:
    manifest = json.loads((model_dir / "manifest.json").read_text())
    steps = [manifest["horizons_ms"].index(float(h)) + 1 for h in HORIZONS_MS]
    half = np.array(manifest["intervals"]["half_width_deg"][f"{COVERAGE:g}"])[np.asarray(steps) - 1]
    names = [c["name"] for c in manifest["channels"]]
    knee = names.index(manifest["target"]["channel"])
    forecasts_of = offline_forecaster(model_dir, STRIDE)  # the service's preprocessing on the raw frames, as a session gets them
    streamed = []
    for trial in trials:
        if len(trial.data) >= manifest["seq_len"]:
            forecast = forecasts_of(trial)
            streamed.append((model_frames(trial, names), forecast.seq, forecast.trajectory))
    rows, running_error = replay(streamed, knee, steps, half)
    rate = float(manifest["sample_rate_hz"])
    return {"scenario": name, "what": what, "model": f"{manifest['name']}/{manifest['version']}",
            "people": sorted({t.subject for t in trials}), "trials": len(streamed),
            "seconds": round(sum(len(d) for d, _, _ in streamed) / rate, 1),
            "calibrated_on": manifest["intervals"]["calibrated_on"], "coverage_target": COVERAGE,
            "rules": {rule: summary(r, rate) for rule, r in rows.items()}, "running_error": running_error}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kneecast.training.interval_shift", description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument("--models", default="models", help="model repository (default: models)")
    parser.add_argument("--synthetic-minutes", type=float, default=2.5, help="synthetic: minutes of each of the 4 modes")
    parser.add_argument("--synthetic-seed", type=int, default=11, help="synthetic: the new person's generator seed (the model's is 0)")
    parser.add_argument("--biomechzoo", help="the biomechZoo C3D folder (omit: no real-data scenario)")
    args = parser.parse_args(argv)
    provenance.record_command(sys.argv[1:] if argv is None else argv, program=("python", "-m", "kneecast.training.interval_shift"))
    models = Path(args.models)
    results = [scenario("synthetic", models / "focalgatednet" / "1", synthetic_trials(args.synthetic_minutes, args.synthetic_seed),
                        f"a synthetic person of seed {args.synthetic_seed} (the model's people: seed 0), every mode in turn")]
    if args.biomechzoo:
        zoo = models / "focalgatednet-biomechzoo" / "2"
        manifest = json.loads((zoo / "manifest.json").read_text())
        for name, people, what in (("biomechzoo", manifest["training_data"]["held_out"], "the real-data model's test people"),
                                   ("biomechzoo-validation", manifest["training_data"]["validation_people"],
                                    "its validation people (they calibrated the intervals and set the error notice's threshold)")):
            results.append(scenario(name, zoo, biomechzoo_trials(Path(args.biomechzoo), manifest, people), what + ", each trial in turn"))
    report = {"question": __doc__.splitlines()[0], "stride": STRIDE, "aci": {"gamma": ACI_GAMMA, "window": ACI_WINDOW},
              "scenarios": results, "provenance": provenance.provenance()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    for r in results:
        for rule, s in r["rules"].items():
            worst = s["stretches"]["worst"] if s["stretches"] else "-"
            print(f"{r['scenario']:10s} {rule:8s} coverage {s['coverage']}  worst 60 s {worst}  width {s['width_deg']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
