"""The FlowNetS encoder (conv1 ... conv6_1), as VO networks initialise it from optical flow."""

from __future__ import annotations

import torch
from torch import nn

from avo_xai.models.vonet.config import FLOWNETS_LAYERS, ModelConfig


class ConvBlock(nn.Sequential):
    """Conv(bias=False) -> BatchNorm2d -> LeakyReLU(0.1), padding (k-1)//2 (FlowNetS 'conv')."""

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int) -> None:
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, stride, padding=(kernel - 1) // 2, bias=False),
            nn.BatchNorm2d(c_out),
            nn.LeakyReLU(0.1, inplace=True),
        )


class FlowNetSEncoder(nn.Module):
    """Ten conv blocks over a stacked frame pair (6 x H x W); output stride 64."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c_in = 6
        for (name, _, kernel, stride), c_out in zip(FLOWNETS_LAYERS, config.channels()):
            self.add_module(name, ConvBlock(c_in, c_out, kernel, stride))
            c_in = c_out
        self.out_channels = c_in

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        x = pair
        for block in self.children():
            x = block(x)
        return x
