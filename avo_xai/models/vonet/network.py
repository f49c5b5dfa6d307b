"""AVO and DeepVO: FlowNetS encoder, optional self-attention, global average pooling, a 2-layer
LSTM and a fully connected head to xi in se(3) (translation first)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn

from avo_xai.models.vonet.attention import SelfAttention
from avo_xai.models.vonet.config import ARCHITECTURES, ModelConfig
from avo_xai.models.vonet.encoder import FlowNetSEncoder
from avo_xai.models.protocol import ContextSpec, default_preprocess

#: (h, c), each (B, layers, hidden). Batch-first, unlike nn.LSTM's (layers, B, hidden), so that
#: tools that split or repeat inputs along dim 0 (captum's step expansion) keep it intact.
LSTMState = tuple[torch.Tensor, torch.Tensor]


@dataclass
class SequenceOutput:
    """Every step of a sequence: xi and the LSTM state *before* the step (what frame t's
    attribution holds fixed), plus the state after the last step."""

    xi: torch.Tensor  # (B, T, 6)
    h: torch.Tensor  # (B, T, layers, hidden)
    c: torch.Tensor
    final: LSTMState

    def state_before(self, t: int) -> LSTMState:
        return self.h[:, t], self.c[:, t]

    def states(self, b: int = 0) -> LSTMState:
        """The state before every step of batch row ``b``, batch-first (one row a step)."""
        return self.h[b], self.c[b]


class VONet(nn.Module):
    """A recurrent VO network over stacked frame pairs (6 x H x W, RGB in [0, 1] minus 0.5).

    Implements :class:`avo_xai.models.protocol.VOModel`: its context is the whole sequence from
    the start, its output is xi already."""

    context = ContextSpec("sequence")

    def __init__(self, arch: str, config: ModelConfig) -> None:
        super().__init__()
        if arch not in ARCHITECTURES:
            raise ValueError(f"unknown architecture {arch!r}; choose one of {ARCHITECTURES}")
        self.arch = arch
        self.config = config
        self.encoder = FlowNetSEncoder(config)
        c = self.encoder.out_channels
        self.attention = (SelfAttention(c, config.attention_dk, config.attention_dv, config.attention_heads)
                          if arch == "avo" else None)
        self.lstm = nn.LSTM(c, config.lstm_hidden, config.lstm_layers, batch_first=True,
                            dropout=config.dropout if config.lstm_layers > 1 else 0.0)
        self.head = nn.Linear(config.lstm_hidden, 6)
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.zeros_(self.head.bias)
        # xi = mean + std * head(h): the head works in whitened units of the training targets
        self.register_buffer("xi_mean", torch.zeros(6))
        self.register_buffer("xi_std", torch.ones(6))

    # -- pieces --------------------------------------------------------------------------------
    def set_target_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.xi_mean.copy_(torch.as_tensor(mean, dtype=self.xi_mean.dtype))
        self.xi_std.copy_(torch.as_tensor(std, dtype=self.xi_std.dtype))

    def features(self, pairs: torch.Tensor) -> torch.Tensor:
        """(N, 6, H, W) -> (N, C) motion features (encoder, attention, GAP)."""
        x = self.encoder(pairs)
        if self.attention is not None:
            x = self.attention(x)
        return x.mean(dim=(2, 3))

    def decode(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.xi_mean + self.xi_std * self.head(hidden)

    def zero_state(self, batch: int, like: torch.Tensor) -> LSTMState:
        shape = (batch, self.config.lstm_layers, self.config.lstm_hidden)
        z = torch.zeros(shape, dtype=like.dtype, device=like.device)
        return z, z.clone()

    def _lstm(self, x: torch.Tensor, state: LSTMState | None):
        """nn.LSTM on batch-first state. cuDNN's LSTM has no backward in eval mode, so it is
        switched off around this call only (input gradients of a frozen model: attribution)."""
        hc = None if state is None else (state[0].transpose(0, 1).contiguous(),
                                         state[1].transpose(0, 1).contiguous())
        ctx = (torch.backends.cudnn.flags(enabled=False)
               if x.is_cuda and not self.training and torch.is_grad_enabled() else contextlib.nullcontext())
        with ctx:
            out, (h, c) = self.lstm(x, hc)
        return out, (h.transpose(0, 1), c.transpose(0, 1))

    # -- the model protocol ----------------------------------------------------------------------
    @property
    def input_size(self) -> tuple[int, int]:
        return tuple(self.config.input_size)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] -> network input (minus 0.5, the FlowNet convention)."""
        return default_preprocess(images)

    def initial_state(self, batch: int, like: torch.Tensor) -> LSTMState:
        return self.zero_state(batch, like)

    def to_xi(self, native: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        return native

    # -- public API ----------------------------------------------------------------------------
    def step(self, pair: torch.Tensor, state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """One recurrent step: (B, 6, H, W) and the state before it -> xi (B, 6), new state."""
        out, new_state = self._lstm(self.features(pair).unsqueeze(1), state)
        return self.decode(out[:, 0]), new_state

    def forward(self, pairs: torch.Tensor, state: LSTMState | None = None,
                encoder_dtype: torch.dtype | None = None) -> tuple[torch.Tensor, LSTMState]:
        """(B, T, 6, H, W) -> xi (B, T, 6) and the final state (one LSTM call: training).

        ``encoder_dtype`` (e.g. torch.bfloat16) runs the encoder and attention under autocast,
        mixed-precision training; the LSTM and the head stay in float32, where the pose is read.
        """
        b, t = pairs.shape[:2]
        flat = pairs.flatten(0, 1)
        if self.encoder.conv1[0].weight.is_contiguous(memory_format=torch.channels_last):
            flat = flat.contiguous(memory_format=torch.channels_last)
        with torch.autocast(flat.device.type, dtype=encoder_dtype or torch.bfloat16, enabled=encoder_dtype is not None):
            f = self.features(flat)
        f = f.to(pairs.dtype).view(b, t, -1)
        out, final = self._lstm(f, state)
        return self.decode(out), final

    def run_features(self, features: torch.Tensor, state: LSTMState | None = None,
                     keep_states: bool = True) -> SequenceOutput:
        """LSTM and head over (B, T, C) features, step by step, keeping the state before each;
        ``keep_states=False``: one LSTM call, xi and the final state only (h and c are empty)."""
        b, t = features.shape[:2]
        if not keep_states:
            out, final = self._lstm(features, state)
            empty = features.new_zeros(b, 0, self.config.lstm_layers, self.config.lstm_hidden)
            return SequenceOutput(xi=self.decode(out), h=empty, c=empty, final=final)
        state = state if state is not None else self.zero_state(b, features)
        hs, cs, xis = [], [], []
        for k in range(t):
            hs.append(state[0])
            cs.append(state[1])
            out, state = self._lstm(features[:, k:k + 1], state)
            xis.append(self.decode(out[:, 0]))
        return SequenceOutput(xi=torch.stack(xis, 1), h=torch.stack(hs, 1), c=torch.stack(cs, 1), final=state)

    def run_sequence(self, pairs: torch.Tensor, state: LSTMState | None = None,
                     encoder_batch: int = 32) -> SequenceOutput:
        """Like forward, but keeps the state before every step (attribution context)."""
        b, t = pairs.shape[:2]
        flat = pairs.flatten(0, 1)
        f = torch.cat([self.features(flat[k:k + encoder_batch]) for k in range(0, len(flat), encoder_batch)])
        return self.run_features(f.view(b, t, -1), state)

    # -- capabilities (avo_xai.models.capabilities) -------------------------------------------
    def frozen_step(self):
        """A frozen copy laid out for input gradients of one step: the engine's fast IG path."""
        from avo_xai.models.vonet.frozen import FrozenStep

        return FrozenStep(self)

    def encode_pairs(self, pairs: torch.Tensor) -> torch.Tensor:
        """(N, 6, H, W) -> (N, C): the per-pair features, batched (with :meth:`run_features`, a
        context pass that can start from a stored state)."""
        return self.features(pairs)

    def export_onnx(self, path, input_size: tuple[int, int] | None = None):
        """One recurrent step as an ONNX graph (onnxruntime inference)."""
        from avo_xai.models.vonet.onnx import export_step

        return export_step(self, path, input_size)

    def onnx_xi(self, session, stack, progress: bool = False):
        """xi of every pair of ``stack`` by an onnxruntime session of :meth:`export_onnx`."""
        from avo_xai.models.vonet.onnx import onnx_sequence_xi

        return onnx_sequence_xi(session, self, stack, progress)

    def randomisation_stages(self) -> list[tuple[str, list[nn.Module]]]:
        """The cascade of the sanity check, top down: head, LSTM, attention, encoder blocks."""
        stages: list[tuple[str, list[nn.Module]]] = [("head", [self.head]), ("lstm", [self.lstm])]
        if self.attention is not None:
            stages.append(("attention", [self.attention]))
        return stages + [(name, [block]) for name, block in reversed(list(self.encoder.named_children()))]

    def describe(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        return f"{self.arch} ({self.config.name}, {n / 1e6:.2f} M parameters)"
