"""The inputs of a command that its ``--out`` must keep apart from, and the checks run on it
before any work (see :func:`avo_xai._fs.check_output_dir`)."""

from __future__ import annotations

import os
from pathlib import Path

from avo_xai._fs import check_output_dir, check_output_file


def model_files(models: str | None) -> list[Path]:
    """The files ``--models`` names (zoo names and paths), without loading them; names that do
    not resolve are left to the loader, which reports them."""
    if not models:
        return []
    from avo_xai.models.registry import model_files as files_of

    return [p for spec in (s.strip() for s in models.split(",")) if spec for p in files_of(spec)]


def data_inputs(kitti_root: str | os.PathLike | None) -> list[Path]:
    """The KITTI root (option or environment) and avo-xai's whole cache folder (built-in data,
    attributions, states, cached masks, exported ONNX models): nothing writes into it but the
    caches themselves."""
    from avo_xai.data.builtin import cache_dir
    from avo_xai.data.kitti import resolve_kitti_root

    root = resolve_kitti_root(kitti_root)
    return ([root] if root is not None else []) + [cache_dir()]


def check_result_out(out: Path, kind: str, kitti_root=None, models: str | None = None,
                     *others: str | os.PathLike | None) -> Path:
    """Check the result folder of an analysis or evaluation command before any work."""
    return check_output_dir(out, [*data_inputs(kitti_root), *model_files(models), *others], kind=kind)


__all__ = ["check_output_dir", "check_output_file", "check_result_out", "data_inputs", "model_files"]
