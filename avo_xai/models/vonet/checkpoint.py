"""Checkpoints: one file with weights, configuration, input size and normalisation, the
training targets' se(3) statistics and provenance. Loading checks that the file is a VO model of
the expected architecture and configuration before any weight is touched."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from avo_xai import __version__
from avo_xai._fs import atomic_file, sha256_of
from avo_xai.errors import CheckpointError
from avo_xai.models.contract import check_batchnorm_statistics
from avo_xai.models.vonet.config import ARCHITECTURES, ModelConfig
from avo_xai.models.vonet.network import VONet

FORMAT = "avo-xai-checkpoint"
FORMAT_VERSION = 1
#: how frames become network input: RGB, value / 255 - 0.5, gray replicated
NORMALISATION = {"channels": "RGB", "scale": 1.0 / 255.0, "offset": -0.5, "gray": "replicate"}


@dataclass
class Checkpoint:
    """A loaded checkpoint (weights stay on the CPU until a model is built)."""

    arch: str
    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    target_mean: np.ndarray  # (6,)
    target_cov: np.ndarray  # (6, 6) covariance of the training targets log(T*)
    provenance: dict = field(default_factory=dict)
    normalisation: dict = field(default_factory=lambda: dict(NORMALISATION))
    path: Path | None = None
    sha256: str | None = None

    @property
    def input_size(self) -> tuple[int, int]:
        return tuple(self.config.input_size)

    @property
    def label(self) -> str:
        return f"{self.arch}/{self.config.name}"

    def build_model(self) -> VONet:
        """A VONet with these weights, in eval mode."""
        model = VONet(self.arch, self.config)
        load_into(model, self)
        return model.eval()


def load_into(model: VONet, ckpt: Checkpoint, any_input_size: bool = False) -> None:
    """Copy ``ckpt``'s weights into ``model``; another architecture or configuration is an error.

    ``any_input_size``: accept weights trained at another input size (the encoder is convolutional
    and pooled globally, so the weights fit; fine-tuning at a new resolution starts this way)."""
    where = ckpt.path or "checkpoint"
    config = ckpt.config.with_input_size(model.config.input_size) if any_input_size else ckpt.config
    if ckpt.arch != model.arch or config != model.config:
        raise CheckpointError(
            f"{where} holds {ckpt.label} weights ({_describe(ckpt.config)}) but the model is "
            f"{model.arch}/{model.config.name} ({_describe(model.config)}); build the model from the "
            "checkpoint (Checkpoint.build_model) or pick a checkpoint of that architecture")
    try:
        missing, unexpected = model.load_state_dict(ckpt.state_dict, strict=False)
    except RuntimeError as err:  # a tensor of another shape: torch lists every one, we name the first
        first = next((ln.strip() for ln in str(err).splitlines() if "size mismatch" in ln), str(err))
        raise CheckpointError(f"{where}: weights do not fit {ckpt.label} ({first.rstrip('.')}); the file is "
                              "damaged or was edited") from None
    if missing or unexpected:
        raise CheckpointError(f"{where}: weights do not fit {ckpt.label} (missing {list(missing)[:4]}, "
                              f"unexpected {list(unexpected)[:4]}); the file is damaged or was edited")


def _describe(c: ModelConfig) -> str:
    return f"width {c.width}, LSTM {c.lstm_layers}x{c.lstm_hidden}, input {c.input_size[0]}x{c.input_size[1]}"


def plain(value: object) -> object:
    """``value`` with numpy scalars and arrays and paths (inside dicts, lists and tuples too) made
    into the plain Python values that weights-only loading accepts."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    if isinstance(value, tuple):
        return tuple(plain(v) for v in value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def save_checkpoint(path: str | os.PathLike, model: VONet, target_mean: np.ndarray,
                    target_cov: np.ndarray, provenance: dict, extra: dict | None = None) -> str:
    """Write atomically; returns the file's sha256. An existing ``path`` is replaced only when it
    is an avo-xai checkpoint (:func:`avo_xai._fs.check_replaceable_file`)."""
    # plain values only: load_checkpoint reads weights-only and refuses numpy scalars or paths
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "arch": model.arch,
        "config": plain(model.config.to_dict()),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "normalisation": dict(NORMALISATION),
        "target_mean": [float(v) for v in np.asarray(target_mean).ravel()],
        "target_cov": np.asarray(target_cov, dtype=float).tolist(),
        "provenance": plain(dict(provenance)) | {"avo_xai_version": __version__,
                                                 "torch_version": str(torch.__version__)},
    }
    if extra:
        payload["extra"] = plain(extra)
    path = Path(path)
    with atomic_file(path, "wb", kind="checkpoint", what="checkpoint") as fh:
        torch.save(payload, fh)
    return sha256_of(path)


def load_checkpoint(path: str | os.PathLike, arch: str | None = None) -> Checkpoint:
    """Read and validate a checkpoint; ``arch`` (if given) must match."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; give a path from `avo-xai train --out` "
                              "or a zoo name (avo-xai zoo lists them)")
    import warnings

    try:
        with warnings.catch_warnings():  # a TorchScript file: torch warns, then fails below
            warnings.filterwarnings("ignore", message=".*looks like a TorchScript archive",
                                    category=UserWarning)
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle, zip and torch errors alike
        raise CheckpointError(f"{path} is not a readable torch checkpoint ({type(err).__name__}); "
                              "give a file written by `avo-xai train`") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an avo-xai VO checkpoint (no '{FORMAT}' header); "
                              "train one with `avo-xai train` or import FlowNetS weights with "
                              "avo_xai.models.vonet.flownet")
    version = payload.get("format_version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise _field_error(path, "format_version", f"is {version!r}, not an integer")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{path} was written by a newer avo-xai (format "
                              f"{payload['format_version']}); upgrade avo-xai")
    if payload.get("arch") not in ARCHITECTURES:
        raise CheckpointError(f"{path} holds an unknown architecture {payload.get('arch')!r}; "
                              f"avo-xai knows {', '.join(ARCHITECTURES)}")
    if arch is not None and payload["arch"] != arch:
        raise CheckpointError(f"{path} holds a {payload['arch']} model, not {arch}; "
                              f"pass a {arch} checkpoint")
    ckpt = Checkpoint(
        arch=payload["arch"], config=_config(path, payload), state_dict=_state_dict(path, payload),
        target_mean=_target_mean(path, payload), target_cov=_target_cov(path, payload),
        provenance=_mapping(path, payload, "provenance", {}),
        normalisation=_mapping(path, payload, "normalisation", dict(NORMALISATION)), path=path,
        sha256=sha256_of(path))
    check_batchnorm_statistics(ckpt.state_dict, str(path), _DAMAGED)
    bad = [k for k, v in ckpt.state_dict.items() if torch.is_floating_point(v) and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{path} holds NaN or infinite weights ({bad[0]}); retrain or use "
                              "an earlier checkpoint")
    return ckpt


#: what to do about a checkpoint with a malformed field
_DAMAGED = "the file is damaged or was edited; retrain with `avo-xai train` or use another checkpoint"
#: relative tolerance on the asymmetry of a covariance (np.cov is symmetric up to rounding)
_SYMMETRY_RTOL = 1e-9


def _field_error(path: Path, name: str, problem: str) -> CheckpointError:
    return CheckpointError(f"{path}: '{name}' {problem}; {_DAMAGED}")


def _a_kind(value: object) -> str:
    """'a list', 'an int': the type of ``value`` for a message."""
    name = type(value).__name__
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


def _state_dict(path: Path, payload: dict) -> dict[str, torch.Tensor]:
    if "state_dict" not in payload:
        raise _field_error(path, "state_dict", "(the weights) is missing")
    state = payload["state_dict"]
    if not isinstance(state, dict):
        raise _field_error(path, "state_dict", f"is {_a_kind(state)}, not a mapping of names to tensors")
    for key, value in state.items():
        if not isinstance(key, str) or not isinstance(value, torch.Tensor):
            raise _field_error(path, "state_dict", f"maps {key!r} to {_a_kind(value)}, not a tensor")
    return state


def _config(path: Path, payload: dict) -> ModelConfig:
    if "config" not in payload:
        raise _field_error(path, "config", "(the model configuration) is missing")
    d = payload["config"]
    if not isinstance(d, dict):
        raise _field_error(path, "config", f"is {_a_kind(d)}, not a mapping")
    fields = ModelConfig.__dataclass_fields__
    unknown = sorted(str(k) for k in d if k not in fields)
    if unknown:
        raise _field_error(path, "config", f"has unknown keys {unknown[:4]}")
    if "name" not in d:
        raise _field_error(path, "config", "has no name")
    for key, value in d.items():
        problem = _config_value_problem(key, value)
        if problem:
            raise _field_error(path, "config", f"{key} is {value!r}, not {problem}")
    try:
        return ModelConfig.from_dict(d)
    except (TypeError, ValueError) as err:
        raise _field_error(path, "config", f"does not make a model configuration ({type(err).__name__})") from None


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: object) -> bool:
    return _is_int(v) or isinstance(v, float) and bool(np.isfinite(v))


def _config_value_problem(key: str, value: object) -> str | None:
    """What a configuration value should be, where it is not that (None: it is fine)."""
    if key == "name":
        return None if isinstance(value, str) and value else "a non-empty string"
    if key == "width":
        return None if _is_number(value) and value > 0 else "a positive number"
    if key == "dropout":
        return None if _is_number(value) and 0 <= value < 1 else "a number in [0, 1)"
    if key == "input_size":
        ok = isinstance(value, (list, tuple)) and len(value) == 2 and all(_is_int(v) and v > 0 for v in value)
        return None if ok else "two positive integers (height, width)"
    return None if _is_int(value) and value > 0 else "a positive integer"


def _array(path: Path, payload: dict, name: str) -> np.ndarray:
    if name not in payload:
        raise _field_error(path, name, "is missing")
    value = payload[name]
    if isinstance(value, (str, bytes, dict)):
        raise _field_error(path, name, f"is {_a_kind(value)}, not numbers")
    try:
        a = np.asarray(value.numpy() if isinstance(value, torch.Tensor) else value, dtype=float)
    except (TypeError, ValueError):
        raise _field_error(path, name, "does not hold numbers only") from None
    return a


def _target_mean(path: Path, payload: dict) -> np.ndarray:
    mean = _array(path, payload, "target_mean")
    if mean.shape != (6,):
        raise _field_error(path, "target_mean", f"has shape {mean.shape}, not 6 numbers (x y z rx ry rz)")
    if not np.isfinite(mean).all():
        raise _field_error(path, "target_mean", "holds NaN or infinite values")
    return mean


def _target_cov(path: Path, payload: dict) -> np.ndarray:
    cov = _array(path, payload, "target_cov")
    if cov.shape != (6, 6):
        raise _field_error(path, "target_cov", f"has shape {cov.shape}, not 6x6")
    problem = target_statistics_problem(np.zeros(6), cov)
    if problem:
        raise _field_error(path, "target_cov", f"is {problem}")
    return cov


def target_statistics_problem(mean: np.ndarray, cov: np.ndarray) -> str | None:
    """Why the training targets' mean and covariance cannot define the paper's loss (None: they can).

    The loss is 1/2 g^T Sigma^-1 g: Sigma must be a finite symmetric positive-definite 6x6 matrix,
    otherwise the loss and its per-axis shares become huge or negative."""
    mean, cov = np.asarray(mean, dtype=float), np.asarray(cov, dtype=float)
    if mean.shape != (6,) or not np.isfinite(mean).all():
        return "a mean that is not 6 finite numbers"
    if cov.shape != (6, 6):
        return f"a covariance of shape {cov.shape}, not 6x6"
    if not np.isfinite(cov).all():
        return "a covariance with NaN or infinite entries"
    scale = float(np.abs(cov).max())
    asym = float(np.abs(cov - cov.T).max())
    if asym > _SYMMETRY_RTOL * scale:
        return f"a covariance that is not symmetric (entries differ by {asym:.3g} of {scale:.3g})"
    smallest = float(np.linalg.eigvalsh(cov).min())
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        smallest = min(smallest, 0.0)
    if smallest <= 0:
        return f"a covariance that is not positive definite (smallest eigenvalue {smallest:.3g})"
    return None


def _mapping(path: Path, payload: dict, name: str, default: dict) -> dict:
    value = payload.get(name, default)
    if not isinstance(value, dict):
        raise _field_error(path, name, f"is {_a_kind(value)}, not a mapping")
    return value
