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


#: a model's name names its files and folders in a result: longer stems are shortened (with a
#: hash of the full one, so that two long names stay apart) to keep every file name legal
MAX_STEM = 64


def _short(stem: str) -> str:
    if len(stem) <= MAX_STEM and not set(stem) & set("/\\\0"):
        return stem
    import hashlib

    clean = "".join("_" if c in "/\\\0" else c for c in stem)
    return f"{clean[:MAX_STEM - 9]}-{hashlib.sha256(stem.encode()).hexdigest()[:8]}"


def display_name(spec: str, card) -> str:
    """Short name for tables, figures and file names: the zoo name, else kind and file stem."""
    from avo_xai.models import zoo

    if spec in zoo.ZOO:
        return spec
    kind = getattr(card, "kind", None)
    if kind == "deepvo-pytorch":
        return f"deepvo-pytorch:{_short(Path(card.path).stem)}"
    if kind == "python":
        factory = (card.provenance or {}).get("factory", "build")
        return f"python:{_short(Path(card.path).stem)}" + (f":{_short(factory)}" if factory != "build" else "")
    name = zoo.display_name(spec, card)
    arch, _, stem = name.partition(":")
    return f"{arch}:{_short(stem)}" if stem else _short(name)
