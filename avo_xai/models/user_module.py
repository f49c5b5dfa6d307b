"""A user's own VO network from a Python file: ``--models python:FILE.py[:FACTORY]``.

The file is imported (which runs it: load only files you trust) and ``FACTORY`` (default
``build``) is called with no arguments. It returns a ``torch.nn.Module`` with an ``input_size``
attribute (H, W) and ``step(pair, state) -> (xi, state)``; the optional members of the model
protocol (``preprocess``, ``initial_state``, ``context``, ``to_xi``, ``trajectory``) have the
defaults of :class:`avo_xai.models.protocol.ModuleAdapter`.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import torch

from avo_xai.errors import CheckpointError
from avo_xai.models.protocol import ModelCard, VOModel, as_vo_model

DEFAULT_FACTORY = "build"


def parse_python_spec(spec: str) -> tuple[Path, str]:
    """``python:FILE.py[:FACTORY]`` -> (file, factory name)."""
    body = spec.removeprefix("python:")
    path, _, factory = body.partition(".py:")
    if factory:
        path += ".py"
    else:
        path, factory = body, DEFAULT_FACTORY
    if not path.endswith(".py"):
        raise CheckpointError(f"--models {spec}: give python:FILE.py or python:FILE.py:FACTORY")
    if not factory.isidentifier():
        raise CheckpointError(f"--models {spec}: {factory!r} is not a Python function name")
    return Path(path).expanduser(), factory


def _model_sha256(path: Path, net: torch.nn.Module) -> str:
    import hashlib

    h = hashlib.sha256(path.read_bytes())
    for key, value in net.state_dict().items():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def load_python_model(spec: str) -> tuple[VOModel, ModelCard]:
    """Import the file of ``spec``, build its model, check the protocol's required members."""
    from avo_xai.models.checkpoint import sha256_of

    path, factory = parse_python_spec(spec)
    if not path.is_file():
        raise CheckpointError(f"model file {path} does not exist; give python:FILE.py[:FACTORY]")
    name = f"avo_xai_user_model_{sha256_of(path)[:12]}"
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    try:
        module_spec.loader.exec_module(module)
    except Exception as err:
        sys.modules.pop(name, None)
        raise CheckpointError(f"importing {path} failed ({type(err).__name__}: {err}); fix the file") from None
    build = getattr(module, factory, None)
    if not callable(build):
        raise CheckpointError(f"{path} has no function {factory}(); define it to return your model, or name "
                              "another as python:FILE.py:FACTORY")
    try:
        net = build()
    except Exception as err:
        raise CheckpointError(f"{path}: {factory}() failed ({type(err).__name__}: {err}); fix the file") from None
    if not isinstance(net, torch.nn.Module):
        raise CheckpointError(f"{path}: {factory}() returned a {type(net).__name__}, not a torch.nn.Module")
    try:
        model = as_vo_model(net, name=f"{path.name}:{factory}")
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: {err}; see 'Explaining your own model' in the README") from None
    # the file and the weights the factory loaded (from wherever) identify the model's results
    card = ModelCard(kind="python", arch=f"{path.stem}", path=path, sha256=_model_sha256(path, net),
                     input_size=model.input_size, target_cov=getattr(net, "target_cov", None),
                     provenance={"file": str(path), "factory": factory})
    return model.eval(), card
