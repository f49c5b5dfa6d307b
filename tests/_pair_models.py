"""Stateless test networks of the generic attribution path that count their gradient passes."""

from __future__ import annotations

from collections.abc import Callable

import torch


class CountingPairModel(torch.nn.Module):
    """tz = activation(<w, pair>), the other outputs 0; ``passes`` holds the rows of every forward
    with gradients flowing (the engine's count of gradient evaluations is checked against it)."""

    input_size = (24, 72)
    context = "none"

    def __init__(self, activation: Callable[[torch.Tensor], torch.Tensor]) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.w = torch.nn.Parameter(torch.randn(6, *self.input_size) * 0.05)
        self.activation = activation
        self.passes: list[int] = []

    def step(self, pair, state):
        if torch.is_grad_enabled() and pair.requires_grad:
            self.passes.append(len(pair))
        tz = self.activation((pair * self.w).sum(dim=(1, 2, 3)))
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), None
