"""FocalGatedNet anchored to the last observation: a learned correction on top of a floor.

Why: the paper-faithful model predicts the knee angle itself, in normalised units around the training
mean. At 1-20 ms the future is almost the present, and a model that must rebuild the present level
from attention over 128 frames makes a level error (degrees at 1 ms, where persistence makes tenths).
NLinear avoids that by subtracting the last value; this variant does the same for FocalGatedNet:

    knee_rel = knee - knee[-1]                 (the window's knee seen relative to its last sample)
    forecast = floor(window) + ramp * FocalGatedNet(window with knee_rel),   ramp[h] = h / pred_len

`floor` is persistence, constant velocity (training/models/floors.py) or a learned per-step blend of
the two that starts as constant velocity (the served variant), and the output head of the
FocalGatedNet core is initialised to zero, so an untrained model IS the floor and training can only
learn corrections that lower the loss. The ramp says that the future starts at the present: the
correction must vanish as the horizon does. Without it (measured, records/2026-12-accuracy-interpolated/accuracy.md) the shared
output head adds ~0.2 deg of noise at 1 ms, where the floors are nearly exact; a ramp over the first
10 steps only let that noise back in on the small real recordings (UCI 1 ms: 0.099 vs 0.047 deg). Subtracting the last
value also fixes the decoder input: its pred_len zero placeholders now mean "hold the last angle" instead of "the training mean".
The core is the paper's model, unchanged (docs/FIDELITY.md), with the same DCF/GLU switches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from kneecast.training.models.floors import ConstantVelocity, FloorConfig, Persistence
from kneecast.training.models.focalgatednet import PRESETS, FocalGatedNet, FocalGatedNetConfig
from kneecast.training.models.config import ModelShape, make_config

ANCHORS = ("blend", "slope", "persistence", "constant-velocity")
# Adam moves a parameter by ~lr per step whatever its gradient's scale; with this gain the per-step
# blend weights can cross their [0, 1] range within the few hundred steps of a CPU budget.
BLEND_GAIN = 20.0


@dataclass(frozen=True)
class AnchoredConfig(FocalGatedNetConfig):
    anchor: str = "blend"  # the floor the correction is added to: see ANCHORS and AnchoredFocalGatedNet
    fit_len: int = 10  # constant velocity: samples its slope is fitted on
    ramp_steps: int | None = None  # scale the correction at step h by min(1, h / ramp_steps); None: pred_len; 0: none
    ramp_origin: ClassVar[int] = 0  # the step whose correction is zero: ramp_h = min(1, (h - origin) / (ramp_steps - origin))
    velocity_at_step1: ClassVar[bool] = False  # slope anchor: step 1's slope weight pinned to 1 (constant velocity)
    blend_ramped: ClassVar[bool] = True  # blend anchor: the weights' departure from 1 ramped like the correction

    def __post_init__(self):
        super().__post_init__()
        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor must be one of {', '.join(ANCHORS)}, got {self.anchor!r}")
        if self.ramp_steps is not None and self.ramp_steps < 0:
            raise ValueError(f"ramp_steps must be >= 0, got {self.ramp_steps}")
        if self.ramp_origin and (self.pred_len if self.ramp_steps is None else self.ramp_steps) < 2:
            raise ValueError("a ramp from step 1 needs at least 2 steps (ramp_steps >= 2, or pred_len >= 2)")
        if not 2 <= self.fit_len <= self.seq_len:
            raise ValueError(f"fit_len must be in 2..seq_len ({self.seq_len}), got {self.fit_len}")


@dataclass(frozen=True)
class FirstStepAnchoredConfig(AnchoredConfig):
    """The ramp starts at step 1: the 1-step forecast is the anchor alone, whatever the training did.
    A subclass, not a field, so the served variant's config (and its bundled manifest) is unchanged."""

    ramp_origin: ClassVar[int] = 1


@dataclass(frozen=True)
class VelocityFirstStepConfig(FirstStepAnchoredConfig):
    """The slope anchor with step 1 pinned to constant velocity (slope weight 1, no correction): on UCI the
    learned step-1 slope ended 0.001 deg behind constant velocity; pinned, step 1 cannot lose to it."""

    velocity_at_step1: ClassVar[bool] = True


@dataclass(frozen=True)
class FreeBlendConfig(FirstStepAnchoredConfig):
    """The step-1 variant whose blend weights move freely from step 2 on: ramped, the departure from
    constant velocity at 10-20 ms is scaled by ~0.1-0.2, and the slope anchor, free there, was 6-13%
    better on synthetic at 10-60 ms. Step 1 stays exactly constant velocity (ramp 0, weight 1)."""

    blend_ramped: ClassVar[bool] = False


class AnchoredFocalGatedNet(nn.Module):
    """anchor "persistence" or "constant-velocity": that floor. "blend": persistence + w_h (constant
    velocity - persistence) with one learned weight per step, initialised to 1 (constant velocity):
    extrapolating the slope wins at 1-20 ms and loses at 100 ms, so each horizon learns how much of it
    to keep, and the untrained model is still exactly constant velocity. The weights' departure from 1
    is ramped like the correction, so near the present the anchor stays constant velocity, the better
    floor there (both versions are measured in records/2026-12-accuracy-interpolated/accuracy.md). "slope": persistence + w_h
    (constant velocity - persistence) with w_h starting at 0 and not ramped: the persistence anchor that
    wins at long horizons, with a learned slope for the first steps (with `velocity_at_step1`, step 1's
    weight is pinned to 1: constant velocity)."""

    def __init__(self, config: AnchoredConfig):
        super().__init__()
        self.config = c = config
        floor = dict(pred_len=c.pred_len, target_index=c.target_index, fit_len=c.fit_len)
        self.persistence = Persistence(FloorConfig(kind="persistence", **floor))
        self.velocity = ConstantVelocity(FloorConfig(kind="constant-velocity", **floor))
        # blend: w_h = 1 + gain * ramp_h * blend_h; slope: w_h = gain * blend_h
        self.blend = nn.Parameter(torch.zeros(c.pred_len), requires_grad=c.anchor in ("blend", "slope"))
        pinned = torch.zeros(c.pred_len)
        pinned[0] = float(c.velocity_at_step1)
        self.register_buffer("pinned", pinned, persistent=False)  # [pred_len]: 1 where the slope weight is fixed at 1
        core_fields = {k: getattr(c, k) for k in FocalGatedNetConfig.__dataclass_fields__}
        self.core = FocalGatedNet(FocalGatedNetConfig(**core_fields))
        nn.init.zeros_(self.core.head.weight)  # untrained model == the floor
        nn.init.zeros_(self.core.head.bias)
        target = torch.zeros(c.n_channels)
        target[c.target_index] = 1.0
        self.register_buffer("target_mask", target, persistent=False)  # [C] one-hot of the knee
        steps = torch.arange(1, c.pred_len + 1, dtype=torch.float32)
        ramp_steps = c.pred_len if c.ramp_steps is None else c.ramp_steps
        origin = c.ramp_origin
        ramp = ((steps - origin) / (ramp_steps - origin)).clamp(max=1.0) if ramp_steps else torch.ones(c.pred_len)
        self.register_buffer("ramp", ramp, persistent=False)  # [pred_len]
        blend_scale = ramp if c.blend_ramped else (ramp > 0).float()
        self.register_buffer("blend_scale", blend_scale, persistent=False)  # [pred_len]: how far each weight may move

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, seq_len, C] -> [B, pred_len]
        last = x[:, -1:, self.config.target_index : self.config.target_index + 1]  # [B, 1, 1]
        relative = x - last * self.target_mask  # knee relative to its last sample, other channels as is
        return self.anchor(x) + self.ramp * self.core(relative)  # [B, pred_len]

    def anchor(self, x: torch.Tensor) -> torch.Tensor:  # [B, seq_len, C] -> [B, pred_len]
        if self.config.anchor == "persistence":
            return self.persistence(x)
        if self.config.anchor == "constant-velocity":
            return self.velocity(x)
        held = self.persistence(x)
        if self.config.anchor == "slope":
            weight = self.pinned + (1 - self.pinned) * BLEND_GAIN * self.blend  # [pred_len]: untrained, persistence
        else:
            weight = 1.0 + BLEND_GAIN * self.blend_scale * self.blend  # [pred_len]: untrained, constant velocity
        return held + weight * (self.velocity(x) - held)


def _build(shape: ModelShape, preset: str, overrides: dict, config=AnchoredConfig, **switches) -> AnchoredFocalGatedNet:
    return AnchoredFocalGatedNet(make_config(config, shape, PRESETS, preset, {**switches, **overrides}))


def build_anchored(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """FocalGatedNet (DCF + GLU) as a correction over a learned per-step blend of the two floors."""
    return _build(shape, preset, overrides, dcf=True, glu=True, anchor="blend")


def build_anchored_step1(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """As `build_anchored`, with the ramp starting at step 1: the 1-step forecast is exactly constant velocity."""
    return _build(shape, preset, overrides, dcf=True, glu=True, anchor="blend", config=FirstStepAnchoredConfig)


def build_anchored_free_blend(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """As `build_anchored_step1`, with the blend weights of steps 2..pred_len unramped (step 1: constant velocity)."""
    return _build(shape, preset, overrides, dcf=True, glu=True, anchor="blend", config=FreeBlendConfig)


def build_anchored_slope(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """Persistence plus a learned per-step slope (starting at 0), the correction ramped from step 1."""
    return _build(shape, preset, overrides, dcf=True, glu=True, anchor="slope", config=FirstStepAnchoredConfig)


def build_anchored_slope_ramp20(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """As `build_anchored_slope`, with the correction ramped over steps 1-20 only (full from step 20 on): the
    unramped persistence anchor was 13-21% better at 40-100 ms, the ramp from step 1 still protects step 1."""
    return _build(shape, preset, {"ramp_steps": 20, **overrides}, dcf=True, glu=True, anchor="slope",
                  config=FirstStepAnchoredConfig)


def build_anchored_slope_cv1(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """As `build_anchored_slope`, with step 1 exactly constant velocity (its slope weight pinned to 1)."""
    return _build(shape, preset, overrides, dcf=True, glu=True, anchor="slope", config=VelocityFirstStepConfig)


def build_anchored_persistence(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """FocalGatedNet (DCF + GLU) as a correction over persistence (NLinear's subtract-last, add-back)."""
    return _build(shape, preset, overrides, dcf=True, glu=True, anchor="persistence")
