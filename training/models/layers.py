"""Building blocks shared by the encoder-decoder models (FocalGatedNet, Transformer, Informer, Autoformer).

Everything here exports to ONNX opset 17 with the TorchScript exporter: sequence lengths come from the
config (Python ints), never from tensor values, and circular padding is written as a concatenation so
no exporter-specific padding mode is needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class EncoderDecoderConfig:
    """The sizes every encoder-decoder model shares; each model's config adds its own switches."""

    seq_len: int
    label_len: int
    pred_len: int
    n_channels: int
    target_index: int
    d_model: int = 64
    n_heads: int = 4
    e_layers: int = 2
    d_layers: int = 1
    d_ff: int = 128
    dropout: float = 0.05


def decoder_input(x: torch.Tensor, label_len: int, pred_len: int) -> torch.Tensor:
    """The thuml decoder input: the last label_len frames of the window, then pred_len zeros."""
    tail = x[:, x.shape[1] - label_len :]  # [B, label_len, C] (label_len may be 0)
    return F.pad(tail, (0, 0, 0, pred_len))  # [B, label_len + pred_len, C]


def circular_pad(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Wrap-around padding of the time axis of [B, C, L]; a concat, so it exports at any opset."""
    return torch.cat([x[..., -pad:], x, x[..., :pad]], dim=-1)


def sinusoidal_position(length: int, d_model: int) -> torch.Tensor:
    """The Transformer's fixed positional table [length, d_model]."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    frequency = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
    table = torch.zeros(length, d_model)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency[: d_model // 2])
    return table


class TokenEmbedding(nn.Module):
    """Value embedding: a kernel-3 circular 1-D convolution, no bias, from channels to d_model."""

    def __init__(self, n_channels: int, d_model: int):
        super().__init__()
        self.conv = nn.Conv1d(n_channels, d_model, kernel_size=3, bias=False)
        nn.init.kaiming_normal_(self.conv.weight, mode="fan_in", nonlinearity="leaky_relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L, C] -> [B, L, d_model]
        return self.conv(circular_pad(x.transpose(1, 2), 1)).transpose(1, 2)


class DataEmbedding(nn.Module):
    """Token embedding (+ sinusoidal position when `max_len`), then dropout; no calendar embedding."""

    def __init__(self, n_channels: int, d_model: int, dropout: float, max_len: int | None):
        super().__init__()
        self.token = TokenEmbedding(n_channels, d_model)
        self.register_buffer("position", sinusoidal_position(max_len, d_model) if max_len else None, persistent=False)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L, C] -> [B, L, d_model]
        h = self.token(x)
        if self.position is not None:
            h = h + self.position[: x.shape[1]]
        return self.dropout(h)


def split_heads(x: torch.Tensor, n_heads: int) -> torch.Tensor:  # [B, L, d] -> [B, h, L, d/h]
    return x.reshape(x.shape[0], x.shape[1], n_heads, -1).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:  # [B, h, L, e] -> [B, L, h*e]
    return x.transpose(1, 2).flatten(2)


def causal_mask(length_q: int, length_k: int, device) -> torch.Tensor:
    """True where query i may see key j (j <= i)."""
    return torch.ones(length_q, length_k, dtype=torch.bool, device=device).tril()


class FullAttention(nn.Module):
    """softmax(Q K^T / sqrt(e)) V per head, with an optional causal mask (-inf before the softmax)."""

    def __init__(self, dropout: float):
        super().__init__()
        self.dropout = nn.Dropout(dropout)

    def forward(self, q, k, v, causal: bool = False):  # [B, h, L, e] each -> [B, h, Lq, e]
        scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
        if causal:
            scores = scores.masked_fill(~causal_mask(q.shape[2], k.shape[2], q.device), float("-inf"))
        return self.dropout(scores.softmax(-1)) @ v


class MultiHeadAttention(nn.Module):
    """Projections around a per-head `mixer` (full, ProbSparse or Auto-Correlation)."""

    def __init__(self, d_model: int, n_heads: int, mixer: nn.Module):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not divisible by n_heads {n_heads}")
        self.n_heads = n_heads
        self.query, self.key, self.value = (nn.Linear(d_model, d_model) for _ in range(3))
        self.mixer = mixer
        self.out = nn.Linear(d_model, d_model)

    def forward(self, x_q, x_kv, causal: bool = False):  # [B, Lq, d], [B, Lk, d] -> [B, Lq, d]
        q, k, v = (split_heads(proj(x), self.n_heads) for proj, x in
                   ((self.query, x_q), (self.key, x_kv), (self.value, x_kv)))
        return self.out(merge_heads(self.mixer(q, k, v, causal)))


class FeedForward(nn.Module):
    """Two position-wise (1x1 convolution = Linear over channels) maps around `activation`."""

    def __init__(self, d_model: int, d_ff: int, dropout: float, activation: nn.Module | None = None, bias: bool = True):
        super().__init__()
        self.up = nn.Linear(d_model, d_ff, bias=bias)
        self.activation = activation if activation is not None else nn.GELU()
        self.down = nn.Linear(d_ff, d_model, bias=bias)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L, d] -> [B, L, d]
        return self.dropout(self.down(self.dropout(self.activation(self.up(x)))))


class EncoderLayer(nn.Module):
    """Post-LayerNorm Transformer encoder layer around any self-attention."""

    def __init__(self, attention: nn.Module, d_model: int, d_ff: int, dropout: float):
        super().__init__()
        self.attention = attention
        self.norm1, self.norm2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.ff = FeedForward(d_model, d_ff, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L, d] -> [B, L, d]
        x = self.norm1(x + self.dropout(self.attention(x, x)))
        return self.norm2(x + self.ff(x))


class DecoderLayer(nn.Module):
    """Post-LayerNorm decoder layer: self-attention, cross-attention over the encoder output, feed-forward."""

    def __init__(self, self_attention: nn.Module, cross_attention: nn.Module, ff: nn.Module, d_model: int,
                 dropout: float, causal: bool):
        super().__init__()
        self.self_attention, self.cross_attention, self.ff = self_attention, cross_attention, ff
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(d_model) for _ in range(3))
        self.dropout = nn.Dropout(dropout)
        self.causal = causal

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:  # [B, Ld, d], [B, Le, d] -> [B, Ld, d]
        x = self.norm1(x + self.dropout(self.self_attention(x, x, causal=self.causal)))
        x = self.norm2(x + self.dropout(self.cross_attention(x, memory)))
        return self.norm3(x + self.ff(x))
