"""FocalGatedNet anchored to the last observation: a learned correction on top of persistence.

Why: the paper-faithful model predicts the knee angle itself, in normalised units around the training
mean. At 1-20 ms the future is almost the present, and a model that must rebuild the present level
from attention over 128 frames makes a level error (degrees at 1 ms, where persistence makes tenths).
NLinear avoids that by subtracting the last value; this model does the same for FocalGatedNet:

    knee_rel = knee - knee[-1]                 (the window's knee seen relative to its last sample)
    anchor   = persistence + w_h * (constant velocity - persistence)      w_h learned per step, from 0
    forecast = anchor + ramp_h * FocalGatedNet(window with knee_rel),     ramp_h = (h - 1) / (pred_len - 1)

The output head of the FocalGatedNet core is initialised to zero and the slope weights to 0, so an
untrained model IS persistence and training can only learn corrections that lower the loss. The ramp
says that the future starts at the present: the correction is zero at step 1, where the anchor alone
(persistence plus a learned share of the velocity) is nearly exact. Subtracting the last value also
fixes the decoder input: its pred_len zero placeholders now mean "hold the last angle" instead of "the
training mean". The core is the paper's model, unchanged (docs/FIDELITY.md), with the same DCF/GLU
switches. Other anchors (a blend starting at constant velocity, plain persistence or constant velocity,
other ramps) lost on validation data (docs/report/accuracy.md, "Choosing the served variant"); history
keeps them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from kneecast.training.models.floors import ConstantVelocity, FloorConfig, Persistence
from kneecast.training.models.focalgatednet import PRESETS, FocalGatedNet, FocalGatedNetConfig
from kneecast.training.models.config import ModelShape, make_config

ANCHORS = ("slope",)  # the one anchor kept; a served model's manifest records it in its config
# Adam moves a parameter by ~lr per step whatever its gradient's scale; with this gain the per-step
# slope weights can cross their [0, 1] range within the few hundred steps of a CPU budget.
BLEND_GAIN = 20.0


@dataclass(frozen=True)
class AnchoredConfig(FocalGatedNetConfig):
    anchor: str = "slope"  # the floor the correction is added to: see ANCHORS
    fit_len: int = 10  # constant velocity: samples its slope is fitted on
    ramp_steps: int | None = None  # the correction at step h scaled by min(1, (h - 1) / (ramp_steps - 1)); None: pred_len; 0: none

    def __post_init__(self):
        super().__post_init__()
        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor must be one of {', '.join(ANCHORS)}, got {self.anchor!r}")
        if self.ramp_steps is not None and self.ramp_steps < 0:
            raise ValueError(f"ramp_steps must be >= 0, got {self.ramp_steps}")
        if (self.pred_len if self.ramp_steps is None else self.ramp_steps) == 1:
            raise ValueError("a ramp from step 1 needs at least 2 steps (ramp_steps >= 2, or pred_len >= 2)")
        if not 2 <= self.fit_len <= self.seq_len:
            raise ValueError(f"fit_len must be in 2..seq_len ({self.seq_len}), got {self.fit_len}")


class AnchoredFocalGatedNet(nn.Module):
    """Persistence + w_h (constant velocity - persistence), w_h = BLEND_GAIN * blend_h starting at 0 and
    not ramped (step 1 learns how much of the velocity to extrapolate), plus the ramped correction."""

    def __init__(self, config: AnchoredConfig):
        super().__init__()
        self.config = c = config
        floor = dict(pred_len=c.pred_len, target_index=c.target_index, fit_len=c.fit_len)
        self.persistence = Persistence(FloorConfig(kind="persistence", **floor))
        self.velocity = ConstantVelocity(FloorConfig(kind="constant-velocity", **floor))
        self.blend = nn.Parameter(torch.zeros(c.pred_len))  # [pred_len] the slope weights / BLEND_GAIN
        core_fields = {k: getattr(c, k) for k in FocalGatedNetConfig.__dataclass_fields__}
        self.core = FocalGatedNet(FocalGatedNetConfig(**core_fields))
        nn.init.zeros_(self.core.head.weight)  # untrained model == persistence
        nn.init.zeros_(self.core.head.bias)
        target = torch.zeros(c.n_channels)
        target[c.target_index] = 1.0
        self.register_buffer("target_mask", target, persistent=False)  # [C] one-hot of the knee
        steps = torch.arange(1, c.pred_len + 1, dtype=torch.float32)
        ramp_steps = c.pred_len if c.ramp_steps is None else c.ramp_steps
        ramp = ((steps - 1) / (ramp_steps - 1)).clamp(max=1.0) if ramp_steps else torch.ones(c.pred_len)
        self.register_buffer("ramp", ramp, persistent=False)  # [pred_len]

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, seq_len, C] -> [B, pred_len]
        last = x[:, -1:, self.config.target_index : self.config.target_index + 1]  # [B, 1, 1]
        relative = x - last * self.target_mask  # knee relative to its last sample, other channels as is
        return self.anchor(x) + self.ramp * self.core(relative)  # [B, pred_len]

    def anchor(self, x: torch.Tensor) -> torch.Tensor:  # [B, seq_len, C] -> [B, pred_len]
        held = self.persistence(x)
        return held + BLEND_GAIN * self.blend * (self.velocity(x) - held)


def build_anchored_slope(shape: ModelShape, preset: str = "compact", **overrides) -> AnchoredFocalGatedNet:
    """FocalGatedNet (DCF + GLU) as a ramped correction over persistence plus a learned per-step slope."""
    return AnchoredFocalGatedNet(make_config(AnchoredConfig, shape, PRESETS, preset, {"dcf": True, "glu": True, **overrides}))
