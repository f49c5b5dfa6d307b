"""Exported step graphs of models that export one (the ``export_onnx`` capability), cached by
the model's hash and input size, and the onnxruntime session that runs them."""

from __future__ import annotations

import os
from pathlib import Path


def cached_onnx(model, card) -> Path:
    """The ONNX step of ``model`` (its ``export_onnx``), exported once per hash and input size."""
    from avo_xai.data.builtin import cache_dir

    h, w = card.input_size
    name = f"{getattr(card, 'kind', 'avo-xai')}-{card.arch}-{(card.sha256 or 'nohash')[:16]}-{h}x{w}.onnx"
    path = cache_dir() / "onnx" / name
    if not path.is_file():
        model.export_onnx(path, (h, w))
    return path


def onnx_session(path: str | os.PathLike, threads: int | None = None):
    """An onnxruntime session on the CPU provider (named explicitly, as onnxruntime asks)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or os.cpu_count() or 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
