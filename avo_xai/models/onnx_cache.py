"""Exported step graphs cached by checkpoint hash, so forward-only jobs can use onnxruntime."""

from __future__ import annotations

from pathlib import Path

from avo_xai.models.checkpoint import Checkpoint
from avo_xai.models.onnx_export import export_step
from avo_xai.models.vonet import VONet


def cached_onnx(model: VONet, ckpt: Checkpoint) -> Path:
    from avo_xai.data.builtin import cache_dir

    h, w = ckpt.input_size
    path = cache_dir() / "onnx" / f"{ckpt.arch}-{(ckpt.sha256 or 'nohash')[:16]}-{h}x{w}.onnx"
    if not path.is_file():
        export_step(model, path, (h, w))
    return path
