"""Which device a heavy command runs on: ``--device auto|cpu|cuda|cuda:N``."""

from __future__ import annotations

import torch

from avo_xai.errors import AvoXaiError

DEVICE_HELP = "cpu, cuda, cuda:N, or auto (CUDA when present)."


def resolve_device(text: str | None, here: bool = True) -> torch.device:
    """The device named by ``text``; a CUDA device that this machine lacks is a one-line error.
    ``here=False``: the device of other machines (a Ray cluster's nodes), which this one need not
    have; the cluster's runner checks its GPUs instead."""
    text = (text or "auto").strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(text)
    except RuntimeError:
        raise AvoXaiError(f"--device {text}: not a device; give {DEVICE_HELP}") from None
    if device.type == "cpu":
        return device
    if device.type != "cuda":
        raise AvoXaiError(f"--device {text}: avo-xai runs on cpu or cuda; give {DEVICE_HELP}")
    if not here:
        return device
    if not torch.cuda.is_available():
        raise AvoXaiError(f"--device {text}: this machine has no CUDA device (torch {torch.__version__}, "
                          f"built {'with' if torch.version.cuda else 'without'} CUDA); use --device cpu")
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise AvoXaiError(f"--device {text}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                          f"cuda:0 to cuda:{torch.cuda.device_count() - 1}")
    return device
