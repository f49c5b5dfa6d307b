"""One entry point for every kind of model ``--models`` names.

- a zoo name (``avo``, ``deepvo``) or the path of an avo-xai checkpoint;
- ``deepvo-pytorch:PATH[:HxW]``: a state_dict saved by ChiWeiHsiao/DeepVO-pytorch;
- ``python:FILE.py[:FACTORY]``: a user's own module (importing the file runs it).

Each gives a :class:`~avo_xai.models.protocol.VOModel` in eval mode on the device asked for,
and what results record of it (a Checkpoint or a ModelCard).
"""

from __future__ import annotations

from pathlib import Path

import torch

from avo_xai.models.protocol import VOModel

KINDS_HELP = ("zoo names (avo, deepvo), avo-xai checkpoint paths, deepvo-pytorch:PATH[:HxW] "
              "(a DeepVO-pytorch state_dict) or python:FILE.py[:FACTORY] (your own module; the file is run)")


def load_model(spec: str, device: torch.device | str = "cpu") -> tuple[VOModel, object]:
    """The model named by ``spec`` and its checkpoint or card, on ``device``."""
    if spec.startswith("deepvo-pytorch:"):
        from avo_xai.models.deepvo_pytorch import load_deepvo_pytorch_spec

        model, card = load_deepvo_pytorch_spec(spec)
    elif spec.startswith("python:"):
        from avo_xai.models.user_module import load_python_model

        model, card = load_python_model(spec)
    else:
        from avo_xai.models import zoo

        model, card = zoo.load(spec)
    return model.to(device).eval(), card


def display_name(spec: str, card) -> str:
    """Short name for tables and figures: the zoo name, else kind and file stem."""
    from avo_xai.models import zoo

    if spec in zoo.ZOO:
        return spec
    kind = getattr(card, "kind", None)
    if kind == "deepvo-pytorch":
        return f"deepvo-pytorch:{Path(card.path).stem}"
    if kind == "python":
        return f"python:{Path(card.path).stem}"
    return zoo.display_name(spec, card)
