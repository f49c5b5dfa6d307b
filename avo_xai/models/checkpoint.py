"""Checkpoints: one file with weights, configuration, input size and normalisation, the
training targets' se(3) statistics and provenance. Loading checks that the file is a VO model of
the expected architecture and configuration before any weight is touched."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from avo_xai import __version__
from avo_xai._fs import atomic_file
from avo_xai.errors import CheckpointError
from avo_xai.models.config import ARCHITECTURES, ModelConfig
from avo_xai.models.vonet import VONet

FORMAT = "avo-xai-checkpoint"
FORMAT_VERSION = 1
#: how frames become network input (SPEC section 3): RGB, value / 255 - 0.5, gray replicated
NORMALISATION = {"channels": "RGB", "scale": 1.0 / 255.0, "offset": -0.5, "gray": "replicate"}


def sha256_of(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
    missing, unexpected = model.load_state_dict(ckpt.state_dict, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{where}: weights do not fit {ckpt.label} (missing {list(missing)[:4]}, "
                              f"unexpected {list(unexpected)[:4]}); the file is damaged or was edited")


def _describe(c: ModelConfig) -> str:
    return f"width {c.width}, LSTM {c.lstm_layers}x{c.lstm_hidden}, input {c.input_size[0]}x{c.input_size[1]}"


def save_checkpoint(path: str | os.PathLike, model: VONet, target_mean: np.ndarray,
                    target_cov: np.ndarray, provenance: dict, extra: dict | None = None) -> str:
    """Write atomically; returns the file's sha256."""
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "arch": model.arch,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "normalisation": dict(NORMALISATION),
        "target_mean": [float(v) for v in np.asarray(target_mean).ravel()],
        "target_cov": np.asarray(target_cov, dtype=float).tolist(),
        "provenance": dict(provenance) | {"avo_xai_version": __version__, "torch_version": str(torch.__version__)},
    }
    if extra:
        payload["extra"] = extra
    path = Path(path)
    with atomic_file(path, "wb") as fh:
        torch.save(payload, fh)
    return sha256_of(path)


def load_checkpoint(path: str | os.PathLike, arch: str | None = None) -> Checkpoint:
    """Read and validate a checkpoint; ``arch`` (if given) must match."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; give a path from `avo-xai train --out` "
                              "or a zoo name (avo-xai zoo lists them)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle, zip and torch errors alike
        raise CheckpointError(f"{path} is not a readable torch checkpoint ({type(err).__name__}); "
                              "give a file written by `avo-xai train`") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an avo-xai VO checkpoint (no '{FORMAT}' header); "
                              "train one with `avo-xai train` or import FlowNetS weights with "
                              "avo_xai.models.flownet")
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(f"{path} was written by a newer avo-xai (format "
                              f"{payload['format_version']}); upgrade avo-xai")
    if payload.get("arch") not in ARCHITECTURES:
        raise CheckpointError(f"{path} holds an unknown architecture {payload.get('arch')!r}; "
                              f"avo-xai knows {', '.join(ARCHITECTURES)}")
    if arch is not None and payload["arch"] != arch:
        raise CheckpointError(f"{path} holds a {payload['arch']} model, not {arch}; "
                              f"pass a {arch} checkpoint")
    ckpt = Checkpoint(
        arch=payload["arch"], config=ModelConfig.from_dict(payload["config"]),
        state_dict=payload["state_dict"], target_mean=np.asarray(payload["target_mean"], float),
        target_cov=np.asarray(payload["target_cov"], float), provenance=payload.get("provenance", {}),
        normalisation=payload.get("normalisation", dict(NORMALISATION)), path=path,
        sha256=sha256_of(path))
    bad = [k for k, v in ckpt.state_dict.items() if torch.is_floating_point(v) and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{path} holds NaN or infinite weights ({bad[0]}); retrain or use "
                              "an earlier checkpoint")
    return ckpt
