"""ONNX export of one recurrent step, (pair, h, c) -> (xi, h, c), and its xi over a sequence."""

from __future__ import annotations

import io
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from avo_xai import __version__
from avo_xai._fs import OUTPUT_KEY, atomic_file

INPUTS = ("pair", "h", "c")
OUTPUTS = ("xi", "h_out", "c_out")


class _Step(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, pair: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        xi, (h2, c2) = self.model.step(pair, (h, c))
        return xi, h2, c2


def export_step(model: nn.Module, path: str | os.PathLike, input_size: tuple[int, int] | None = None) -> Path:
    """Write a single-file ONNX graph of one step with a dynamic batch dimension.

    States are batch-first, (B, layers, hidden), as everywhere in avo-xai. The model's
    metadata_props name it an avo-xai ONNX export, so that a later export may replace it; an
    existing ``path`` that is anything else raises :class:`~avo_xai.errors.OutputError`.
    """
    import onnx

    path = Path(path)
    h, w = input_size or model.config.input_size
    step = _Step(model).eval()  # the exporter restores the wrapper's mode recursively: keep it eval
    # an example batch of 2: a batch-1 example lets some exporters fix the batch dimension at 1
    example = (torch.zeros(2, 6, h, w), *model.zero_state(2, torch.zeros(1)))
    with atomic_file(path, "wb", kind="onnx", what="ONNX file") as fh:
        buf = io.BytesIO()  # in memory: a file object never gets external data (.onnx.data) beside it
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(step, example, buf, dynamo=False, opset_version=17, input_names=list(INPUTS),
                              output_names=list(OUTPUTS),
                              dynamic_axes={n: {0: "batch"} for n in INPUTS + OUTPUTS})
        proto = onnx.load_model_from_string(buf.getvalue())
        for key, value in ((OUTPUT_KEY, "onnx"), ("avo_xai_version", __version__)):
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        fh.write(proto.SerializeToString())
    return path


def onnx_sequence_xi(session, model: nn.Module, stack, progress: bool = False) -> np.ndarray:
    """xi of every pair of ``stack``, one step of the exported graph at a time from a zero state."""
    from avo_xai._progress import tqdm

    h, c = (s.numpy() for s in model.zero_state(1, torch.zeros(1)))
    xis = []
    for k in tqdm(range(1, len(stack.frames)), desc=f"{model.arch} {stack.sequence.seq} (onnxruntime)",
                  unit="pair", disable=not progress, leave=False):
        xi, h, c = session.run(None, {"pair": stack.model_pairs(model, k, k + 1).numpy(), "h": h, "c": c})
        xis.append(xi[0])
    return np.asarray(xis, dtype=np.float64)
