"""Informer (Zhou et al., AAAI 2021): ProbSparse self-attention and self-attention distilling.

ProbSparse attention scores only the u = factor * ceil(ln L) queries whose sparsity measurement
M(q) = max_j(q k_j) - mean_j(q k_j), estimated on u sampled keys, is largest; the other queries get
the mean of V (or its running sum when causal). Training samples keys at random as the paper does;
eval mode samples them on a fixed stride, so a trained model's forecast is a pure function of its
input and exports to ONNX exactly. Defaults are the reference code's (factor 5, 2 encoder layers with
distilling, 1 decoder layer, GELU), sized by the preset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from kneecast.training.models.layers import (
    DataEmbedding, DecoderLayer, EncoderDecoderConfig, EncoderLayer, FeedForward, FullAttention,
    MultiHeadAttention, circular_pad, decoder_input,
)
from kneecast.training.models.config import ModelShape, make_config


@dataclass(frozen=True)
class InformerConfig(EncoderDecoderConfig):
    factor: int = 5  # u = factor * ceil(ln L) sampled keys and scored queries
    distil: bool = True  # halve the sequence between encoder layers


PRESETS = {
    "compact": dict(d_model=64, n_heads=4, e_layers=2, d_layers=1, d_ff=128, dropout=0.05),
    "paper": dict(d_model=512, n_heads=8, e_layers=2, d_layers=1, d_ff=2048, dropout=0.05),
}


def stride_sample(length_q: int, length_k: int, n: int, device) -> torch.Tensor:
    """n keys per query, evenly spaced and offset by the query index: deterministic, covers all keys."""
    step = length_k // n
    return (torch.arange(length_q, device=device)[:, None] + step * torch.arange(n, device=device)[None, :]) % length_k


class ProbAttention(nn.Module):
    """ProbSparse attention per head: full scores only for the top-u queries by sparsity measurement."""

    def __init__(self, factor: int, dropout: float):
        super().__init__()
        self.factor = factor
        self.dropout = nn.Dropout(dropout)

    def forward(self, q, k, v, causal: bool = False):  # [B, h, L, e] each -> [B, h, Lq, e]
        length_q, length_k, e = q.shape[2], k.shape[2], q.shape[3]
        n_keys = min(self.factor * math.ceil(math.log(length_k)), length_k)
        n_top = min(self.factor * math.ceil(math.log(length_q)), length_q)
        if self.training:
            sample = torch.randint(length_k, (length_q, n_keys), device=q.device)
        else:
            sample = stride_sample(length_q, length_k, n_keys, q.device)  # [Lq, n_keys]
        qk_sample = (q.unsqueeze(-2) @ k[:, :, sample].transpose(-2, -1)).squeeze(-2)  # [B, h, Lq, n_keys]
        sparsity = qk_sample.amax(-1) - qk_sample.sum(-1) / length_k  # M(q) [B, h, Lq]
        top = sparsity.topk(n_top, dim=-1).indices  # [B, h, n_top]
        q_top = q.gather(2, top.unsqueeze(-1).expand(-1, -1, -1, e))  # [B, h, n_top, e]
        scores = q_top @ k.transpose(-2, -1) / math.sqrt(e)  # [B, h, n_top, Lk]
        if causal:  # a selected query at position p sees keys 0..p
            later = torch.arange(length_k, device=q.device) > top.unsqueeze(-1)
            scores = scores.masked_fill(later, float("-inf"))
        attended = self.dropout(scores.softmax(-1)) @ v  # [B, h, n_top, e]
        # The lazy queries get the mean of V, or its running sum under the causal mask (reference code).
        context = v.cumsum(-2) if causal else v.mean(-2, keepdim=True).expand(-1, -1, length_q, -1)
        return context.scatter(2, top.unsqueeze(-1).expand(-1, -1, -1, v.shape[3]), attended)


class DistilConv(nn.Module):
    """Self-attention distilling: circular conv, BatchNorm, ELU, max-pool with stride 2 (L -> ceil(L/2))."""

    def __init__(self, d_model: int):
        super().__init__()
        self.conv = nn.Conv1d(d_model, d_model, kernel_size=3)
        self.norm = nn.BatchNorm1d(d_model)
        self.activation = nn.ELU()
        self.pool = nn.MaxPool1d(kernel_size=3, stride=2, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L, d] -> [B, ceil(L/2), d]
        y = self.conv(circular_pad(x.transpose(1, 2), 1))
        return self.pool(self.activation(self.norm(y))).transpose(1, 2)


class Informer(nn.Module):
    def __init__(self, config: InformerConfig):
        super().__init__()
        self.config = c = config
        self.enc_embedding = DataEmbedding(c.n_channels, c.d_model, c.dropout, max_len=c.seq_len)
        self.dec_embedding = DataEmbedding(c.n_channels, c.d_model, c.dropout, max_len=c.label_len + c.pred_len)
        self.encoder = nn.ModuleList(
            EncoderLayer(MultiHeadAttention(c.d_model, c.n_heads, ProbAttention(c.factor, c.dropout)), c.d_model, c.d_ff, c.dropout)
            for _ in range(c.e_layers)
        )
        self.distil = nn.ModuleList(DistilConv(c.d_model) for _ in range(c.e_layers - 1)) if c.distil else nn.ModuleList()
        self.enc_norm = nn.LayerNorm(c.d_model)
        self.decoder = nn.ModuleList(
            DecoderLayer(
                MultiHeadAttention(c.d_model, c.n_heads, ProbAttention(c.factor, c.dropout)),
                MultiHeadAttention(c.d_model, c.n_heads, FullAttention(c.dropout)),
                FeedForward(c.d_model, c.d_ff, c.dropout), c.d_model, c.dropout, causal=True,
            )
            for _ in range(c.d_layers)
        )
        self.dec_norm = nn.LayerNorm(c.d_model)
        self.head = nn.Linear(c.d_model, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, seq_len, C] -> [B, pred_len]
        c = self.config
        memory = self.enc_embedding(x)  # [B, seq_len, d]
        for i, layer in enumerate(self.encoder):
            memory = layer(memory)
            if i < len(self.distil):
                memory = self.distil[i](memory)  # halves the length
        memory = self.enc_norm(memory)
        h = self.dec_embedding(decoder_input(x, c.label_len, c.pred_len))  # [B, label_len+pred_len, d]
        for layer in self.decoder:
            h = layer(h, memory)
        return self.head(self.dec_norm(h))[:, -c.pred_len :, 0]  # [B, pred_len]


def build_informer(shape: ModelShape, preset: str = "compact", **overrides) -> Informer:
    return Informer(make_config(InformerConfig, shape, PRESETS, preset, overrides))
