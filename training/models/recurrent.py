"""LSTM and GRU baselines: a recurrent encoder over the window, a linear head to the whole future.

The paper compares against LSTM (Hochreiter & Schmidhuber 1997) and GRU without giving their sizes;
we use the common direct multi-step form: run the cell over all `seq_len` frames of all channels and
map the last layer's final hidden state to `pred_len` outputs in one shot (no autoregressive rollout,
so every horizon is predicted from the same state, like the Transformer models).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from kneecast.training.models.config import ModelShape, make_config


@dataclass(frozen=True)
class RecurrentConfig:
    cell: str  # "lstm" | "gru"
    n_channels: int
    pred_len: int
    hidden: int = 64
    layers: int = 2
    dropout: float = 0.05  # between stacked layers only (PyTorch semantics)


PRESETS = {
    "compact": dict(hidden=64, layers=2),
    "paper": dict(hidden=512, layers=2),  # width matched to the paper's d_model
}


class RecurrentForecaster(nn.Module):
    def __init__(self, config: RecurrentConfig):
        super().__init__()
        self.config = config
        cell = {"lstm": nn.LSTM, "gru": nn.GRU}[config.cell]
        self.rnn = cell(
            config.n_channels, config.hidden, num_layers=config.layers, batch_first=True,
            dropout=config.dropout if config.layers > 1 else 0.0,
        )
        self.head = nn.Linear(config.hidden, config.pred_len)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.rnn(x)  # [B, seq_len, hidden]
        return self.head(out[:, -1])  # [B, pred_len]


def _build(cell: str, shape: ModelShape, preset: str, overrides: dict) -> RecurrentForecaster:
    return RecurrentForecaster(make_config(RecurrentConfig, shape, PRESETS, preset, overrides, cell=cell))


def build_lstm(shape: ModelShape, preset: str = "compact", **overrides) -> RecurrentForecaster:
    return _build("lstm", shape, preset, overrides)


def build_gru(shape: ModelShape, preset: str = "compact", **overrides) -> RecurrentForecaster:
    return _build("gru", shape, preset, overrides)
