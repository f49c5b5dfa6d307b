"""A frozen copy of a VO network laid out for input gradients of one recurrent step.

Integrated gradients needs, per step, the forward pass and the gradient with respect to the input
only. Three exact rewrites make that cheaper than the model as trained:

- BatchNorm (eval) is folded into the convolution before it (torch's ``fuse_conv_bn_eval``).
- The first convolution is affine, so the straight-line path x_b + a (x - x_b) in input space maps
  to the straight line z_b + a (z - z_b) in its output space. The path is integrated there, and the
  integrated gradient is pulled back to the input once per frame (``stem_input_gradient``), instead
  of running the 6-channel convolution and its input gradient at every step.
- The LSTM runs as one ``torch.lstm_cell`` per layer with the state as a constant: nn.LSTM's
  backward also computes weight gradients, which cost more than the rest of the step's head.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from avo_xai.errors import AvoXaiError
from avo_xai.models.vonet.encoder import ConvBlock


class FrozenStep(nn.Module):
    """One step of ``model`` (pair -> xi with the state before it held fixed), weights frozen."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        m = copy.deepcopy(model).eval()
        convs, slopes = [], []
        for block in m.encoder.children():
            if not isinstance(block, ConvBlock):
                raise AvoXaiError(f"unexpected encoder block {type(block).__name__}; expected FlowNetS ConvBlocks")
            conv, bn, act = block
            convs.append(fuse_conv_bn_eval(conv, bn))
            slopes.append(act.negative_slope)
        self.stem = convs[0]
        self.convs = nn.ModuleList(convs[1:])
        self.slopes = slopes
        self.attention = m.attention
        self.lstm = m.lstm
        self.head = m.head
        self.register_buffer("xi_mean", m.xi_mean.clone())
        self.register_buffer("xi_std", m.xi_std.clone())
        self.layers, self.hidden = m.config.lstm_layers, m.config.lstm_hidden
        for p in self.parameters():
            p.requires_grad_(False)
        self.to(memory_format=torch.channels_last)

    def bytes_per_sample(self, size: tuple[int, int], device=None) -> int:
        """Rough bytes kept for backward per IG step: outputs of every layer after the stem, x2."""
        with torch.no_grad():
            z = self.stem_output(torch.zeros(1, 6, *size, device=device))
            total = z.numel()
            x = z.permute(0, 3, 1, 2)
            for conv in self.convs:
                x = conv(x)
                total += x.numel()
        return 2 * 4 * total

    def stem_output(self, pair: torch.Tensor) -> torch.Tensor:
        """First convolution of the (N, 6, H, W) pair (affine in the pair), as a contiguous
        (N, H', W', C) tensor: the channels_last data without strides, so that captum's
        interpolation, flattening and summation over steps copy nothing."""
        with torch.no_grad():
            return self.stem(pair.contiguous(memory_format=torch.channels_last)).permute(0, 2, 3, 1).contiguous()

    def stem_input_gradient(self, grad: torch.Tensor, pair_shape) -> torch.Tensor:
        """Pull a gradient w.r.t. the stem's (N, H', W', C) output back to the pair (the stem's
        transpose)."""
        return torch.nn.grad.conv2d_input(tuple(pair_shape), self.stem.weight, grad.permute(0, 3, 1, 2),
                                          stride=self.stem.stride, padding=self.stem.padding)

    def check_state(self, h: torch.Tensor, batch: int) -> None:
        if h.dim() != 3 or h.shape[0] != batch or h.shape[1:] != (self.layers, self.hidden):
            raise AvoXaiError(f"recurrent state of shape {tuple(h.shape)} does not fit a batch of {batch}: "
                              f"states must be batch-first (B, layers, hidden)")

    def features_from_stem(self, z: torch.Tensor) -> torch.Tensor:
        """(N, H', W', C) stem output -> (N, C_out) motion features."""
        x = F.leaky_relu(z.permute(0, 3, 1, 2), self.slopes[0])  # channels_last view; not in place:
        # z is the leaf captum differentiates
        for conv, slope in zip(self.convs, self.slopes[1:]):
            x = F.leaky_relu(conv(x), slope, inplace=True)
        if self.attention is not None:
            x = self.attention(x)
        return x.mean(dim=(2, 3))

    def lstm_step(self, f: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Top-layer output of one LSTM step from batch-first (B, layers, hidden) state."""
        self.check_state(h, f.shape[0])
        x = f
        for k in range(self.layers):
            x, _ = torch.lstm_cell(x, (h[:, k], c[:, k]), getattr(self.lstm, f"weight_ih_l{k}"),
                                   getattr(self.lstm, f"weight_hh_l{k}"), getattr(self.lstm, f"bias_ih_l{k}"),
                                   getattr(self.lstm, f"bias_hh_l{k}"))
        return x

    def lstm_cells(self, f: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """One LSTM step from batch-first (B, layers, hidden) state: the top layer's output and
        the state after the step, batch-first (paths through several steps, as the lag profile's)."""
        self.check_state(h, f.shape[0])
        x, hs, cs = f, [], []
        for k in range(self.layers):
            x, ck = torch.lstm_cell(x, (h[:, k], c[:, k]), getattr(self.lstm, f"weight_ih_l{k}"),
                                    getattr(self.lstm, f"weight_hh_l{k}"), getattr(self.lstm, f"bias_ih_l{k}"),
                                    getattr(self.lstm, f"bias_hh_l{k}"))
            hs.append(x)
            cs.append(ck)
        return x, torch.stack(hs, 1), torch.stack(cs, 1)

    def decode(self, out: torch.Tensor) -> torch.Tensor:
        return self.xi_mean + self.xi_std * self.head(out)

    def xi_from_stem(self, z: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.decode(self.lstm_step(self.features_from_stem(z), h, c))
