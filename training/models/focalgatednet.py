"""FocalGatedNet (Saoud et al.): a Transformer encoder-decoder whose decoder uses Dynamic Contextual
Focus (DCF) attention and a Gated Linear Unit (GLU) feed-forward, and its ablations.

Follows the paper, not its public code; docs/FIDELITY.md lists every difference and why. The switches
`dcf` and `glu` give the paper's ablation table: both (FocalGatedNet), DCF only, GLU only, neither
(the base Transformer, full attention and a GELU feed-forward in the decoder).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from kneecast.training.models.layers import (
    DataEmbedding, DecoderLayer, EncoderDecoderConfig, EncoderLayer, FeedForward, FullAttention, MultiHeadAttention,
    causal_mask, decoder_input, merge_heads, split_heads,
)
from kneecast.training.models.config import ModelShape, make_config


@dataclass(frozen=True)
class FocalGatedNetConfig(EncoderDecoderConfig):
    dcf: bool = True  # decoder attention: DCF (True) or full multi-head attention (False)
    glu: bool = True  # decoder feed-forward: GLU (True) or GELU (False)
    glu_axis: str = "time"  # "time": gate over the label_len+pred_len steps (reference code); "channel": over d_ff
    dcf_scale: str | float = "paper"  # "paper" 1/sqrt(d_model*h), "reference" 1/sqrt(d_model/h), or a number
    causal_decoder: bool = True  # mask the decoder self-attention (thuml convention; DCF applies it as A*M)

    def __post_init__(self):
        if self.glu_axis not in ("time", "channel"):
            raise ValueError(f"glu_axis must be 'time' or 'channel', got {self.glu_axis!r}")
        if isinstance(self.dcf_scale, str) and self.dcf_scale not in ("paper", "reference"):
            raise ValueError(f"dcf_scale must be 'paper', 'reference' or a number, got {self.dcf_scale!r}")

    @property
    def decoder_len(self) -> int:
        return self.label_len + self.pred_len

    @property
    def scale(self) -> float:
        if self.dcf_scale == "paper":
            return 1.0 / math.sqrt(self.d_model * self.n_heads)
        if self.dcf_scale == "reference":
            return 1.0 / math.sqrt(self.d_model / self.n_heads)
        return float(self.dcf_scale)


PRESETS = {
    # Measured choice: trains in minutes on 2 CPU cores, ~1 ms batch-1 in onnxruntime (docs/FIDELITY.md).
    "compact": dict(d_model=64, n_heads=4, e_layers=2, d_layers=1, d_ff=128, dropout=0.05),
    # The paper's sizes (seq_len 128, label_len 64, pred_len 100, 40 channels come from the window shape).
    "paper": dict(d_model=512, n_heads=8, e_layers=3, d_layers=2, d_ff=2048, dropout=0.05),
}


class DCFAttention(nn.Module):
    """Dynamic Contextual Focus attention, the paper's equations read dimensionally consistently:

    A = softmax(Q K^T * s) (* M), C = A V (heads merged), W = Dropout(softmax(C)) over the d_model
    features, O = [W ; V] W_O with W_O: 2*d_model -> d_model.
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float, scale: float, cross: bool):
        super().__init__()
        self.n_heads, self.scale, self.cross = n_heads, scale, cross
        self.query, self.key, self.value = (nn.Linear(d_model, d_model) for _ in range(3))
        self.dropout = nn.Dropout(dropout)
        self.out = nn.Linear(2 * d_model, d_model)

    def forward(self, x_q, x_kv, causal: bool = False):  # [B, Lq, d], [B, Lk, d] -> [B, Lq, d]
        q, k = split_heads(self.query(x_q), self.n_heads), split_heads(self.key(x_kv), self.n_heads)
        v = self.value(x_kv)  # [B, Lk, d]
        a = (q @ k.transpose(-2, -1) * self.scale).softmax(-1)  # [B, h, Lq, Lk]
        if causal:
            a = a * causal_mask(a.shape[2], a.shape[3], a.device)  # eq. (3): A ⊙ M, after the softmax
        c = merge_heads(a @ split_heads(v, self.n_heads))  # contextual focus [B, Lq, d]
        w = self.dropout(c.softmax(-1))  # focus weights over the d_model features [B, Lq, d]
        # Eq. (6) concatenates W with V. In self-attention V has the query length, so we do exactly that.
        # In cross-attention V has the ENCODER length (Lk != Lq) and cannot be concatenated with W, so we
        # concatenate with C (= A V, V brought to the query length by the attention itself) instead.
        partner = c if self.cross else v
        return self.out(torch.cat([w, partner], dim=-1))


class GLU(nn.Module):
    """GLU(x) = sigmoid(W_g x) * (W_h x), along the time axis (mixes time steps) or the channel axis."""

    def __init__(self, size: int, axis: str):
        super().__init__()
        self.axis = axis
        self.gate, self.linear = nn.Linear(size, size), nn.Linear(size, size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, L, d_ff] -> [B, L, d_ff]
        if self.axis == "time":
            x = x.transpose(1, 2)  # [B, d_ff, L]: one learned map over the L steps, shared by channels
        y = torch.sigmoid(self.gate(x)) * self.linear(x)
        return y.transpose(1, 2) if self.axis == "time" else y


class FocalGatedNet(nn.Module):
    def __init__(self, config: FocalGatedNetConfig):
        super().__init__()
        self.config = c = config
        self.enc_embedding = DataEmbedding(c.n_channels, c.d_model, c.dropout, max_len=c.seq_len)
        self.dec_embedding = DataEmbedding(c.n_channels, c.d_model, c.dropout, max_len=c.decoder_len)
        self.encoder = nn.ModuleList(
            EncoderLayer(MultiHeadAttention(c.d_model, c.n_heads, FullAttention(c.dropout)), c.d_model, c.d_ff, c.dropout)
            for _ in range(c.e_layers)
        )
        self.enc_norm = nn.LayerNorm(c.d_model)
        self.decoder = nn.ModuleList(self._decoder_layer() for _ in range(c.d_layers))
        self.dec_norm = nn.LayerNorm(c.d_model)
        self.head = nn.Linear(c.d_model, 1)

    def _decoder_layer(self) -> DecoderLayer:
        c = self.config
        if c.dcf:
            self_attn = DCFAttention(c.d_model, c.n_heads, c.dropout, c.scale, cross=False)
            cross_attn = DCFAttention(c.d_model, c.n_heads, c.dropout, c.scale, cross=True)
        else:
            self_attn, cross_attn = (MultiHeadAttention(c.d_model, c.n_heads, FullAttention(c.dropout)) for _ in range(2))
        gate = GLU(c.decoder_len if c.glu_axis == "time" else c.d_ff, c.glu_axis) if c.glu else None
        return DecoderLayer(self_attn, cross_attn, FeedForward(c.d_model, c.d_ff, c.dropout, gate), c.d_model,
                            c.dropout, causal=c.causal_decoder)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, seq_len, C] -> [B, pred_len]
        c = self.config
        memory = self.enc_embedding(x)  # [B, seq_len, d]
        for layer in self.encoder:
            memory = layer(memory)
        memory = self.enc_norm(memory)
        h = self.dec_embedding(decoder_input(x, c.label_len, c.pred_len))  # [B, label_len+pred_len, d]
        for layer in self.decoder:
            h = layer(h, memory)  # cross-attention reads the encoder output
        return self.head(self.dec_norm(h))[:, -c.pred_len :, 0]  # [B, pred_len]


def _build(shape: ModelShape, preset: str, overrides: dict, **switches) -> FocalGatedNet:
    return FocalGatedNet(make_config(FocalGatedNetConfig, shape, PRESETS, preset, {**switches, **overrides}))


def build_focalgatednet(shape: ModelShape, preset: str = "compact", **overrides) -> FocalGatedNet:
    return _build(shape, preset, overrides, dcf=True, glu=True)


def build_dcf_only(shape: ModelShape, preset: str = "compact", **overrides) -> FocalGatedNet:
    return _build(shape, preset, overrides, dcf=True, glu=False)


def build_glu_only(shape: ModelShape, preset: str = "compact", **overrides) -> FocalGatedNet:
    return _build(shape, preset, overrides, dcf=False, glu=True)


def build_transformer(shape: ModelShape, preset: str = "compact", **overrides) -> FocalGatedNet:
    """The vanilla Transformer baseline = FocalGatedNet with neither DCF nor GLU."""
    return _build(shape, preset, overrides, dcf=False, glu=False)
