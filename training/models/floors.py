"""Floors every model must beat: persistence and constant-velocity extrapolation of the knee angle.

Parameter-free modules with the zoo's interface. They work in normalised space on the target channel,
which is exact: z-normalisation is affine, so holding or linearly extrapolating the normalised angle
is the same forecast as doing it in degrees. Training skips them (they have no parameters).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from kneecast.training.models.config import UNSIZED_PRESETS, ModelShape, make_config


@dataclass(frozen=True)
class FloorConfig:
    kind: str  # "persistence" | "constant-velocity"
    pred_len: int
    target_index: int
    fit_len: int = 10  # constant velocity: samples the slope is fitted on (10 ms at 1 kHz)


class Persistence(nn.Module):
    """The last observed knee angle, held for the whole horizon."""

    def __init__(self, config: FloorConfig):
        super().__init__()
        self.config = config

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = x[:, -1, self.config.target_index]  # [B]
        return last.unsqueeze(1).expand(-1, self.config.pred_len)  # [B, pred_len]


class ConstantVelocity(nn.Module):
    """Least-squares line through the last `fit_len` knee samples, extended into the future.

    A fitted slope rather than a two-point difference, because a single-sample difference amplifies
    goniometer noise `pred_len` times."""

    def __init__(self, config: FloorConfig):
        super().__init__()
        self.config = config
        n = config.fit_len
        t = torch.arange(n, dtype=torch.float32) - (n - 1) / 2  # centred sample times
        self.register_buffer("slope_weights", t / (t**2).sum(), persistent=False)  # slope = y @ w
        self.register_buffer("steps", torch.arange(1, config.pred_len + 1, dtype=torch.float32) + (n - 1) / 2, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        recent = x[:, -self.config.fit_len :, self.config.target_index]  # [B, fit_len]
        centre = recent.mean(dim=1, keepdim=True)  # the fitted line's value at the centre time
        slope = recent @ self.slope_weights  # [B], normalised units per sample
        return centre + slope.unsqueeze(1) * self.steps  # [B, pred_len]


def _config(kind: str, shape: ModelShape, preset: str, overrides: dict) -> FloorConfig:
    config = make_config(FloorConfig, shape, UNSIZED_PRESETS, preset, overrides, kind=kind)
    if not 2 <= config.fit_len <= shape.spec.seq_len:
        raise ValueError(f"{kind}: fit_len must be in 2..seq_len ({shape.spec.seq_len}), got {config.fit_len}")
    return config


def build_persistence(shape: ModelShape, preset: str = "compact", **overrides) -> Persistence:
    return Persistence(_config("persistence", shape, preset, overrides))


def build_constant_velocity(shape: ModelShape, preset: str = "compact", **overrides) -> ConstantVelocity:
    return ConstantVelocity(_config("constant-velocity", shape, preset, overrides))
