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

import numpy as np
import torch

from avo_xai.errors import CheckpointError
from avo_xai.models.contract import check_contract, check_target_cov
from avo_xai.models.protocol import ModelCard, VOModel, anchored, as_vo_model
from avo_xai.models.registry import ModelFamily, register_family, stem_name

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


def _model_sha256(path: Path, net: torch.nn.Module, factory: str, fingerprint: str, target_cov) -> str:
    import hashlib

    h = hashlib.sha256(path.read_bytes())
    h.update(f"factory={factory} probe={fingerprint}".encode())
    if target_cov is not None:
        h.update(np.ascontiguousarray(target_cov, dtype=np.float64).tobytes())
    for key, value in net.state_dict().items():
        h.update(key.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


#: the modules of users' model files loaded in this process, by name (see register_user_module)
USER_MODULES: dict[str, object] = {}


def register_user_module(module) -> None:
    """Remember a user's model module, so that a runner can ship it to its workers by value (the
    workers cannot import it by name: it exists only in this process)."""
    USER_MODULES[module.__name__] = module


def load_python_model(spec: str) -> tuple[VOModel, ModelCard]:
    """Import the file of ``spec``, build its model, check the protocol's required members."""
    from avo_xai._fs import sha256_of

    path, factory = parse_python_spec(spec)
    if not path.is_file():
        raise CheckpointError(f"model file {path} does not exist; give python:FILE.py[:FACTORY]")
    name = f"avo_xai_user_model_{sha256_of(path)[:12]}"
    module_spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[name] = module  # dataclasses and pickling look the module up by name
    try:
        module_spec.loader.exec_module(module)
    except SystemExit as err:  # a script's sys.exit() must not end avo-xai with its status
        sys.modules.pop(name, None)
        raise CheckpointError(f"importing {path} called sys.exit({err.code!r}); a model file must only define "
                              f"{factory}() (put script code under if __name__ == '__main__':)") from None
    except Exception as err:
        sys.modules.pop(name, None)
        raise CheckpointError(f"importing {path} failed ({type(err).__name__}: {err}); fix the file") from None
    build = getattr(module, factory, None)
    if not callable(build):
        raise CheckpointError(f"{path} has no function {factory}(); define it to return your model, or name "
                              "another as python:FILE.py:FACTORY")
    try:
        net = build()
    except SystemExit as err:
        raise CheckpointError(f"{path}: {factory}() called sys.exit({err.code!r}); it must return the model") from None
    except Exception as err:
        raise CheckpointError(f"{path}: {factory}() failed ({type(err).__name__}: {err}); fix the file") from None
    if not isinstance(net, torch.nn.Module):
        raise CheckpointError(f"{path}: {factory}() returned a {type(net).__name__}, not a torch.nn.Module")
    who = f"{path.name}:{factory}"
    try:
        model = as_vo_model(net, name=who)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: {err}; see 'Explaining your own model' in the README") from None
    target_cov = check_target_cov(getattr(net, "target_cov", None), who)
    model.eval()
    report = check_contract(model, who)
    if report.unread_frames:  # analysed, with zero maps of the frames it does not read
        model = anchored(model, who)
    register_user_module(module)
    # the file and the weights the factory loaded (from wherever) identify the model's results
    # ... and what the model computes: the factory, the target covariance and the probe's outputs
    # and gradients, which see the modules the file imports and the code the weights run through
    sha = _model_sha256(path, net, factory, report.fingerprint, target_cov)
    card = ModelCard(kind="python", arch=f"{path.stem}", path=path, sha256=sha, input_size=model.input_size,
                     target_cov=target_cov, provenance={"file": str(path), "factory": factory,
                                                        "probe_fingerprint": report.fingerprint})
    return model.eval(), card


def _files(spec: str) -> list[Path]:
    try:
        return [parse_python_spec(spec)[0]]
    except CheckpointError:
        return []


def _display(spec: str, card) -> str:
    factory = (card.provenance or {}).get("factory", DEFAULT_FACTORY)
    return stem_name("python", card.path) + (f":{factory}" if factory != DEFAULT_FACTORY else "")


FAMILY = register_family(ModelFamily(
    name="python", prefix="python:", load=load_python_model, files=_files, display=_display,
    help="python:FILE.py[:FACTORY], your own module (the file is imported, which runs it)"))
