"""Autoformer (Wu et al., NeurIPS 2021): series decomposition blocks and Auto-Correlation.

Auto-Correlation finds the top-k lags of the query/key circular cross-correlation (averaged over heads
and channels) and aggregates V rolled by those lags, weighted by the softmax of their correlations.
The correlation is computed with a fixed real-DFT basis (a matmul): the same numbers as the
reference code's rfft/irfft, exact at these lengths, and exportable to ONNX opset 17 without FFT ops.
Every block decomposes its output into seasonal + trend (moving average); the decoder accumulates
the trends of the target channel and refines the seasonal part. Defaults are the reference code's
(moving average 25, factor 1, 2 encoder + 1 decoder layers, GELU, bias-free feed-forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from kneecast.training.models.layers import (
    DataEmbedding, EncoderDecoderConfig, FeedForward, MultiHeadAttention, circular_pad, decoder_input,
)
from kneecast.training.models.config import ModelShape, make_config


@dataclass(frozen=True)
class AutoformerConfig(EncoderDecoderConfig):
    factor: int = 1  # k = int(factor * ln L) lags
    moving_avg: int = 25  # trend window (odd, so the decomposition keeps the length)

    def __post_init__(self):
        if self.moving_avg % 2 == 0:
            raise ValueError(f"moving_avg must be odd to keep the sequence length, got {self.moving_avg}")


PRESETS = {
    "compact": dict(d_model=64, n_heads=4, e_layers=2, d_layers=1, d_ff=128, dropout=0.05),
    "paper": dict(d_model=512, n_heads=8, e_layers=2, d_layers=1, d_ff=2048, dropout=0.05),
}


class SeriesDecomposition(nn.Module):
    """x = seasonal + trend, trend = moving average with the ends repeated (length preserved)."""

    def __init__(self, kernel: int):
        super().__init__()
        self.pad = (kernel - 1) // 2
        self.average = nn.AvgPool1d(kernel, stride=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # [B, L, C] -> 2 x [B, L, C]
        padded = torch.cat([x[:, :1].repeat(1, self.pad, 1), x, x[:, -1:].repeat(1, self.pad, 1)], dim=1)
        trend = self.average(padded.transpose(1, 2)).transpose(1, 2)
        return x - trend, trend


class AutoCorrelation(nn.Module):
    """Period-based dependencies and time-delay aggregation for queries of a fixed `length`."""

    def __init__(self, factor: int, length: int):
        super().__init__()
        self.length, self.top_k = length, max(1, int(factor * math.log(length)))
        t = torch.arange(length, dtype=torch.float64)
        f = torch.arange(length // 2 + 1, dtype=torch.float64)
        angle = 2 * math.pi * t[:, None] * f[None, :] / length  # [L, F]
        weight = torch.where((f == 0) | (2 * f == length), 1.0, 2.0) / length  # irfft's Hermitian fold
        self.register_buffer("cos", angle.cos().float(), persistent=False)  # forward real DFT
        self.register_buffer("sin", angle.sin().float(), persistent=False)
        self.register_buffer("icos", (weight[:, None] * angle.T.cos()).float(), persistent=False)  # inverse [F, L]
        self.register_buffer("isin", (weight[:, None] * angle.T.sin()).float(), persistent=False)

    def mean_correlation(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """irfft(rfft(q) * conj(rfft(k))) over time, averaged over heads and channels: [B, h, L, e] -> [B, L]."""
        q, k = q.transpose(-2, -1), k.transpose(-2, -1)  # [B, h, e, L]
        q_re, q_im, k_re, k_im = q @ self.cos, -(q @ self.sin), k @ self.cos, -(k @ self.sin)  # [B, h, e, F]
        s_re = (q_re * k_re + q_im * k_im).mean(dim=(1, 2))  # cross-spectrum, channel mean [B, F]
        s_im = (q_im * k_re - q_re * k_im).mean(dim=(1, 2))
        return s_re @ self.icos - s_im @ self.isin  # [B, L]

    def forward(self, q, k, v, causal: bool = False):  # [B, h, L, e] each -> [B, h, Lq, e]; no mask (reference)
        length_k = k.shape[2]
        if length_k < self.length:  # cross-attention onto a shorter encoder: zero-pad keys and values
            k, v = (F.pad(t, (0, 0, 0, self.length - length_k)) for t in (k, v))
        else:
            k, v = k[:, :, : self.length], v[:, :, : self.length]
        weights, lags = self.mean_correlation(q, k).topk(self.top_k, dim=-1)  # per sample [B, k]
        weights = weights.softmax(-1)
        doubled = torch.cat([v, v], dim=2)  # [B, h, 2L, e]: a roll is a window into it
        steps = torch.arange(self.length, device=v.device)
        out = torch.zeros_like(v)
        for i in range(self.top_k):
            index = (steps[None, :] + lags[:, i : i + 1])[:, None, :, None].expand(-1, v.shape[1], -1, v.shape[3])
            out = out + doubled.gather(2, index) * weights[:, i, None, None, None]  # V rolled by lag i
        return out


class SeasonalLayerNorm(nn.Module):
    """LayerNorm minus its time mean (the reference's `my_Layernorm`), for the seasonal part."""

    def __init__(self, d_model: int):
        super().__init__()
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(x)
        return x - x.mean(dim=1, keepdim=True)


class AutoformerEncoderLayer(nn.Module):
    def __init__(self, c: AutoformerConfig):
        super().__init__()
        self.attention = MultiHeadAttention(c.d_model, c.n_heads, AutoCorrelation(c.factor, c.seq_len))
        self.ff = FeedForward(c.d_model, c.d_ff, c.dropout, bias=False)
        self.decomp1, self.decomp2 = SeriesDecomposition(c.moving_avg), SeriesDecomposition(c.moving_avg)
        self.dropout = nn.Dropout(c.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L, d] -> [B, L, d] (seasonal part)
        x, _ = self.decomp1(x + self.dropout(self.attention(x, x)))
        x, _ = self.decomp2(x + self.ff(x))
        return x


class AutoformerDecoderLayer(nn.Module):
    def __init__(self, c: AutoformerConfig):
        super().__init__()
        length = c.label_len + c.pred_len
        self.self_attention = MultiHeadAttention(c.d_model, c.n_heads, AutoCorrelation(c.factor, length))
        self.cross_attention = MultiHeadAttention(c.d_model, c.n_heads, AutoCorrelation(c.factor, length))
        self.ff = FeedForward(c.d_model, c.d_ff, c.dropout, bias=False)
        self.decomp1, self.decomp2, self.decomp3 = (SeriesDecomposition(c.moving_avg) for _ in range(3))
        self.trend = nn.Conv1d(c.d_model, 1, kernel_size=3, bias=False)  # trend residual -> target channel
        self.dropout = nn.Dropout(c.dropout)

    def forward(self, x, memory):  # [B, Ld, d], [B, Le, d] -> seasonal [B, Ld, d], trend residual [B, Ld, 1]
        x, trend1 = self.decomp1(x + self.dropout(self.self_attention(x, x)))
        x, trend2 = self.decomp2(x + self.dropout(self.cross_attention(x, memory)))
        x, trend3 = self.decomp3(x + self.ff(x))
        residual = self.trend(circular_pad((trend1 + trend2 + trend3).transpose(1, 2), 1)).transpose(1, 2)
        return x, residual


class Autoformer(nn.Module):
    def __init__(self, config: AutoformerConfig):
        super().__init__()
        self.config = c = config
        self.decomp = SeriesDecomposition(c.moving_avg)
        self.enc_embedding = DataEmbedding(c.n_channels, c.d_model, c.dropout, max_len=None)  # no position
        self.dec_embedding = DataEmbedding(c.n_channels, c.d_model, c.dropout, max_len=None)
        self.encoder = nn.ModuleList(AutoformerEncoderLayer(c) for _ in range(c.e_layers))
        self.enc_norm = SeasonalLayerNorm(c.d_model)
        self.decoder = nn.ModuleList(AutoformerDecoderLayer(c) for _ in range(c.d_layers))
        self.dec_norm = SeasonalLayerNorm(c.d_model)
        self.head = nn.Linear(c.d_model, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, seq_len, C] -> [B, pred_len]
        c = self.config
        seasonal, trend = self.decomp(x)  # [B, seq_len, C] each
        target = slice(c.target_index, c.target_index + 1)
        future_mean = x[:, :, target].mean(dim=1, keepdim=True).expand(-1, c.pred_len, -1)  # [B, pred_len, 1]
        trend = torch.cat([trend[:, c.seq_len - c.label_len :, target], future_mean], dim=1)  # [B, Ld, 1]
        memory = self.enc_embedding(x)
        for layer in self.encoder:
            memory = layer(memory)
        memory = self.enc_norm(memory)
        h = self.dec_embedding(decoder_input(seasonal, c.label_len, c.pred_len))  # [B, Ld, d]
        for layer in self.decoder:
            h, residual = layer(h, memory)
            trend = trend + residual
        return (trend + self.head(self.dec_norm(h)))[:, -c.pred_len :, 0]  # [B, pred_len]


def build_autoformer(shape: ModelShape, preset: str = "compact", **overrides) -> Autoformer:
    return Autoformer(make_config(AutoformerConfig, shape, PRESETS, preset, overrides))
