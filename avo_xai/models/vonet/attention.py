"""The SAGAN-style self-attention block of AVO (paper section 3.2)."""

from __future__ import annotations

import math

import torch
from torch import nn


class SelfAttention(nn.Module):
    """X' = X + gamma * W_o concat_h[softmax(Q_h^T K_h / sqrt(d_k)) V_h^T], gamma initialised to 0.

    Q, K and V are 1x1 convolutions of the input (d_k, d_k, d_v channels per head); the softmax
    runs over the n = H'W' key positions, so each row of the n x n attention map sums to one.
    """

    def __init__(self, channels: int, d_k: int = 128, d_v: int = 128, heads: int = 1) -> None:
        super().__init__()
        self.heads, self.d_k, self.d_v = heads, d_k, d_v
        self.query = nn.Conv2d(channels, heads * d_k, 1)
        self.key = nn.Conv2d(channels, heads * d_k, 1)
        self.value = nn.Conv2d(channels, heads * d_v, 1)
        self.out = nn.Conv2d(heads * d_v, channels, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def attention_map(self, x: torch.Tensor) -> torch.Tensor:
        """(B, heads, n, n) attention weights (rows sum to 1)."""
        b, _, h, w = x.shape
        q = self.query(x).view(b, self.heads, self.d_k, h * w)
        k = self.key(x).view(b, self.heads, self.d_k, h * w)
        return torch.softmax(q.transpose(2, 3) @ k / math.sqrt(self.d_k), dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        lam = self.attention_map(x)
        v = self.value(x).view(b, self.heads, self.d_v, h * w)
        o = lam @ v.transpose(2, 3)  # (B, heads, n, d_v)
        o = o.permute(0, 1, 3, 2).reshape(b, self.heads * self.d_v, h, w)
        return x + self.gamma * self.out(o)
