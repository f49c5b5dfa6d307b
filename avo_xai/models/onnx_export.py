"""ONNX export of one recurrent step, (pair, h, c) -> (xi, h, c), and an onnxruntime session."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch
from torch import nn

from avo_xai._fs import atomic_file
from avo_xai.models.vonet import VONet

INPUTS = ("pair", "h", "c")
OUTPUTS = ("xi", "h_out", "c_out")


class _Step(nn.Module):
    def __init__(self, model: VONet) -> None:
        super().__init__()
        self.model = model

    def forward(self, pair: torch.Tensor, h: torch.Tensor, c: torch.Tensor):
        xi, (h2, c2) = self.model.step(pair, (h, c))
        return xi, h2, c2


def export_step(model: VONet, path: str | os.PathLike, input_size: tuple[int, int] | None = None) -> Path:
    """Write a single-file ONNX graph of one step with a dynamic batch dimension.

    States are batch-first, (B, layers, hidden), as everywhere in avo-xai.
    """
    path = Path(path)
    h, w = input_size or model.config.input_size
    step = _Step(model).eval()  # the exporter restores the wrapper's mode recursively: keep it eval
    # an example batch of 2: a batch-1 example lets some exporters fix the batch dimension at 1
    example = (torch.zeros(2, 6, h, w), *model.zero_state(2, torch.zeros(1)))
    with atomic_file(path, "wb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(step, example, fh, dynamo=False, opset_version=17, input_names=list(INPUTS),
                          output_names=list(OUTPUTS), dynamic_axes={n: {0: "batch"} for n in INPUTS + OUTPUTS})
    return path


def onnx_session(path: str | os.PathLike, threads: int | None = None):
    """An onnxruntime session on the CPU provider (named explicitly, as onnxruntime asks)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or os.cpu_count() or 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
