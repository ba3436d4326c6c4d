"""DEC_phi: the query decoder the teacher's global and local streams share.

``kind="transformer"``: ``layers`` post-norm DETR/TransFusion decoder layers (self-attention among the
queries of a frame, cross-attention to the BEV feature map, FFN); positions enter as additive
sinusoidal encodings on queries and keys. ``kind="mlp"``: ``layers`` residual MLP blocks on
``query + position`` (no attention), for the smallest CPU budgets.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn


class DecoderLayer(nn.Module):
    """One post-norm transformer decoder layer on (B, Q, C) queries and (B, M, C) memory."""

    def __init__(self, channels: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(channels, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(channels, ffn), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn, channels))
        self.norm1 = nn.LayerNorm(channels)
        self.norm2 = nn.LayerNorm(channels)
        self.norm3 = nn.LayerNorm(channels)
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        pos: torch.Tensor,
        padding: torch.Tensor,
        memory: torch.Tensor | None,
        memory_pos: torch.Tensor | None,
    ) -> torch.Tensor:
        q = x + pos
        x = self.norm1(x + self.drop(self.self_attn(q, q, x, key_padding_mask=padding, need_weights=False)[0]))
        if memory is not None:
            k = memory + memory_pos
            x = self.norm2(x + self.drop(self.cross_attn(x + pos, k, memory, need_weights=False)[0]))
        return self.norm3(x + self.drop(self.ffn(x)))


class MLPLayer(nn.Module):
    """Residual MLP block on ``query + position``."""

    def __init__(self, channels: int, ffn: int):
        super().__init__()
        self.ffn = nn.Sequential(nn.Linear(channels, ffn), nn.ReLU(inplace=True), nn.Linear(ffn, channels))
        self.norm = nn.LayerNorm(channels)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.ffn(x + pos))


class QueryDecoder(nn.Module):
    """DEC_phi: (B, Q, C) query features -> (B, Q, C) decoded features.

    ``forward(queries, query_pos, query_valid, memory, memory_pos)``: ``query_pos`` (B, Q, C) positional
    encodings, ``query_valid`` (B, Q) bool (False for padding queries, which others do not attend to),
    ``memory``/``memory_pos`` (B, M, C) flattened BEV features and their encodings (ignored by ``mlp``).
    """

    def __init__(
        self,
        channels: int,
        layers: int = 2,
        heads: int = 4,
        ffn: int = 128,
        kind: Literal["transformer", "mlp"] = "transformer",
        dropout: float = 0.0,
    ):
        super().__init__()
        if kind not in ("transformer", "mlp"):
            raise ValueError(f"decoder kind must be 'transformer' or 'mlp', got {kind!r}")
        self.kind = kind
        if kind == "transformer":
            self.layers = nn.ModuleList(DecoderLayer(channels, heads, ffn, dropout) for _ in range(layers))
        else:
            self.layers = nn.ModuleList(MLPLayer(channels, ffn) for _ in range(layers))

    def forward(
        self,
        queries: torch.Tensor,
        query_pos: torch.Tensor,
        query_valid: torch.Tensor,
        memory: torch.Tensor | None = None,
        memory_pos: torch.Tensor | None = None,
    ) -> torch.Tensor:
        x = queries
        if self.kind == "mlp":
            for layer in self.layers:
                x = layer(x, query_pos)
            return x
        padding = ~query_valid.bool()
        # A frame without any valid query would give all-masked attention rows (NaN): let it attend to slot 0.
        padding[padding.all(dim=1), 0] = False
        for layer in self.layers:
            x = layer(x, query_pos, padding, memory, memory_pos)
        return x


def prediction_head(channels: int, out: int, bias: list[float] | float | None = None) -> nn.Sequential:
    """``Linear -> ReLU -> Linear`` per-query head; ``bias`` initialises the output bias (a scalar
    prior such as -2.19 for class logits, or one value per output)."""
    head = nn.Sequential(nn.Linear(channels, channels), nn.ReLU(inplace=True), nn.Linear(channels, out))
    if bias is not None:
        with torch.no_grad():
            head[-1].bias.copy_(torch.as_tensor(bias, dtype=head[-1].bias.dtype).expand(out))
    return head
