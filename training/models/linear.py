"""DLinear and NLinear (Zeng et al., "Are Transformers Effective for Time Series Forecasting?", 2023).

Both are one linear map along time, shared across channels (LTSF-Linear's default `individual=False`).
With the paper's "MS" setting (all channels in, the knee out) a channel-shared temporal map makes the
knee forecast depend on the knee's own history only, so we apply it to the target channel alone: the
same output as running it on every channel and keeping the target, for 1/C of the work. That is why
these models shine at 1 ms and fade at long horizons: they cannot read the EMG that leads the motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from kneecast.training.models.config import UNSIZED_PRESETS, ModelShape, make_config


@dataclass(frozen=True)
class LinearConfig:
    kind: str  # "dlinear" | "nlinear"
    seq_len: int
    pred_len: int
    target_index: int
    moving_avg: int = 25  # DLinear's trend kernel (reference default)


class MovingAverage(nn.Module):
    """Trend by a moving average with the ends padded by repetition, so the output keeps the length."""

    def __init__(self, kernel: int):
        super().__init__()
        self.kernel = kernel

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L]
        front, back = (self.kernel - 1) // 2, self.kernel // 2
        padded = torch.cat([x[:, :1].expand(-1, front), x, x[:, -1:].expand(-1, back)], dim=1)
        return F.avg_pool1d(padded.unsqueeze(1), self.kernel, stride=1).squeeze(1)


class DLinear(nn.Module):
    """Decompose into trend (moving average) + remainder; one linear map each; sum."""

    def __init__(self, config: LinearConfig):
        super().__init__()
        self.config = config
        self.trend = MovingAverage(config.moving_avg)
        self.linear_trend = nn.Linear(config.seq_len, config.pred_len)
        self.linear_seasonal = nn.Linear(config.seq_len, config.pred_len)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        series = x[:, :, self.config.target_index]  # [B, seq_len]
        trend = self.trend(series)
        return self.linear_trend(trend) + self.linear_seasonal(series - trend)  # [B, pred_len]


class NLinear(nn.Module):
    """Subtract the last value, one linear map, add it back: robust to level shifts."""

    def __init__(self, config: LinearConfig):
        super().__init__()
        self.config = config
        self.linear = nn.Linear(config.seq_len, config.pred_len)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        series = x[:, :, self.config.target_index]  # [B, seq_len]
        last = series[:, -1:]
        return self.linear(series - last) + last  # [B, pred_len]


def build_dlinear(shape: ModelShape, preset: str = "compact", **overrides) -> DLinear:
    return DLinear(make_config(LinearConfig, shape, UNSIZED_PRESETS, preset, overrides, kind="dlinear"))


def build_nlinear(shape: ModelShape, preset: str = "compact", **overrides) -> NLinear:
    return NLinear(make_config(LinearConfig, shape, UNSIZED_PRESETS, preset, overrides, kind="nlinear"))
