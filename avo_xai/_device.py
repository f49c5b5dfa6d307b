"""Which device a heavy command runs on: ``--device auto|cpu|cuda|cuda:N``."""

from __future__ import annotations

import re

import torch

from avo_xai.errors import AvoXaiError

DEVICE_HELP = "cpu, cuda, cuda:N, or auto (CUDA when present)."
# the names avo-xai runs on, as written (no "CPU", no "cpu:1", no empty name)
_DEVICE = re.compile(r"auto|cpu|cuda(:\d{1,3})?")


def resolve_device(text: str | None, here: bool = True) -> torch.device:
    """The device named by ``text`` (exactly ``auto``, ``cpu``, ``cuda`` or ``cuda:N``); a CUDA
    device that this machine lacks is a one-line error. ``here=False``: the device of other
    machines (a Ray cluster's nodes), which this one need not have; the cluster's runner checks
    its GPUs instead."""
    text = "auto" if text is None else text
    if not _DEVICE.fullmatch(text):
        raise AvoXaiError(f"--device {text!r}: not a device; give {DEVICE_HELP}")
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(text)
    if device.type == "cpu":
        return device
    if not here:
        return device
    if not torch.cuda.is_available():
        raise AvoXaiError(f"--device {text}: this machine has no CUDA device (torch {torch.__version__}, "
                          f"built {'with' if torch.version.cuda else 'without'} CUDA); use --device cpu")
    if device.index is not None and device.index >= torch.cuda.device_count():
        raise AvoXaiError(f"--device {text}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                          f"cuda:0 to cuda:{torch.cuda.device_count() - 1}")
    return device
