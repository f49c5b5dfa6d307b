"""Initialise the encoder from FlowNetS weights in ClementPinard/FlowNetPytorch's layout
(``flownets_bn_EPE2.459.pth``: ``{"arch": "flownets_bn", "state_dict": {"conv1.0.weight", ...}}``).

The mapping is strict: every encoder tensor must be present with the right shape, and any key
that is neither encoder nor FlowNetS decoder is an error, because silent partial loading is a
known complaint about DeepVO ports.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from avo_xai.errors import CheckpointError
from avo_xai.models.vonet.config import FLOWNETS_LAYERS
from avo_xai.models.vonet.network import VONet

#: parts of FlowNetS that a VO encoder does not use (the flow decoder)
DECODER_PREFIXES = ("deconv", "predict_flow", "upsampled_flow")
_ENCODER_NAMES = tuple(name for name, *_ in FLOWNETS_LAYERS)


def _read(source: str | os.PathLike | dict) -> tuple[dict, str]:
    if isinstance(source, dict):
        return source, "the given state dict"
    path = Path(source)
    if not path.is_file():
        raise CheckpointError(f"FlowNetS weights {path} do not exist; download flownets_bn_EPE2.459.pth "
                              "from FlowNetPytorch and give its path")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"{path} is not a readable torch file ({type(err).__name__})") from None
    return data, str(path)


def flownets_encoder_state(source: str | os.PathLike | dict, model: VONet) -> dict[str, torch.Tensor]:
    """The encoder's state dict taken from FlowNetS weights; raises on any mismatch."""
    data, where = _read(source)
    state = data.get("state_dict", data) if isinstance(data, dict) else None
    if not isinstance(state, dict):
        raise CheckpointError(f"{where} holds no state dict; expected FlowNetPytorch's "
                              "{'arch': ..., 'state_dict': {...}} layout")
    odd = next((k for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)), None)
    if odd is not None:
        raise CheckpointError(f"{where} maps {odd!r} to {type(state[odd]).__name__} {state[odd]!r:.40}, not a "
                              "tensor; give FlowNetPytorch's flownets_bn weights")
    state = {k.removeprefix("module."): v for k, v in state.items()}
    expected = model.encoder.state_dict()
    missing = sorted(k for k in expected if k not in state)
    unexpected = sorted(k for k in state if k not in expected and not k.startswith(DECODER_PREFIXES))
    if missing or unexpected:
        hint = (" (bias-free convs with BatchNorm are needed: use flownets_bn, not flownets)"
                if any(k.endswith(".0.bias") or ".2." in k for k in unexpected) else "")
        raise CheckpointError(f"{where} does not fit the FlowNetS-BN encoder: missing keys {missing[:8]}"
                              f"{' ...' if len(missing) > 8 else ''}, unexpected keys {unexpected[:8]}"
                              f"{' ...' if len(unexpected) > 8 else ''}{hint}")
    wrong = [(k, tuple(state[k].shape), tuple(v.shape)) for k, v in expected.items()
             if tuple(state[k].shape) != tuple(v.shape)]
    if wrong:
        k, got, want = wrong[0]
        raise CheckpointError(f"{where}: {k} has shape {got} but the {model.config.name} encoder needs "
                              f"{want} ({len(wrong)} tensors differ); FlowNetS weights fit width 1.0 "
                              "configurations such as 'paper'")
    return {k: state[k] for k in expected}


def load_flownets_encoder(model: VONet, source: str | os.PathLike | dict) -> list[str]:
    """Copy FlowNetS encoder weights into ``model.encoder``; returns the layers loaded."""
    model.encoder.load_state_dict(flownets_encoder_state(source, model), strict=True)
    return list(_ENCODER_NAMES)
