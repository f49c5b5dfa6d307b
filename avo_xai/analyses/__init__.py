"""Analyses built on the attribution engine, each with the result kind it writes: saliency, loss
traces, salient-category consistency, trust checks, scenarios and odometry evaluation.
Importing this package registers every kind (what ``avo-xai report --from`` reads)."""

from __future__ import annotations

import importlib
import pkgutil


def register_all() -> None:
    """Import every analysis module, so that their result kinds are registered."""
    for info in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{info.name}")
