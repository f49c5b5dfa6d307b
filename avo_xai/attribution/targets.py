"""What an attribution explains: small callables from xi (B, 6) to one scalar per example.

Translation and rotation live in different units (metres, radians) and are never summed: a
target is one se(3) component, the translation norm, the rotation norm, or the paper's
frame-to-frame loss against ground truth.
"""

from __future__ import annotations

import numpy as np
import torch

from avo_xai.errors import AvoXaiError
from avo_xai.training.loss import geodesic_residual

COMPONENTS = ("tx", "ty", "tz", "rx", "ry", "rz")
TARGETS = COMPONENTS + ("trans_norm", "rot_norm", "loss")
_EPS = 1e-12  # keeps the norm's gradient finite at exactly zero motion


class Component:
    def __init__(self, name: str) -> None:
        self.name = name
        self.index = COMPONENTS.index(name)
        self.unit = "m" if self.index < 3 else "rad"

    def __call__(self, xi: torch.Tensor, T_star: torch.Tensor | None = None) -> torch.Tensor:
        return xi[:, self.index]


class TranslationNorm:
    name, unit = "trans_norm", "m"

    def __call__(self, xi: torch.Tensor, T_star: torch.Tensor | None = None) -> torch.Tensor:
        return torch.sqrt((xi[:, :3] ** 2).sum(-1) + _EPS**2)


class RotationNorm:
    name, unit = "rot_norm", "rad"

    def __call__(self, xi: torch.Tensor, T_star: torch.Tensor | None = None) -> torch.Tensor:
        return torch.sqrt((xi[:, 3:] ** 2).sum(-1) + _EPS**2)


class FrameLoss:
    """1/2 g^T Sigma^-1 g against the ground-truth increment of the frame (needs poses)."""

    name, unit = "loss", ""

    def __init__(self, target_cov: np.ndarray) -> None:
        self.sigma_inv = torch.as_tensor(np.linalg.inv(np.asarray(target_cov, float)), dtype=torch.float32)

    def __call__(self, xi: torch.Tensor, T_star: torch.Tensor | None = None) -> torch.Tensor:
        if T_star is None:
            raise AvoXaiError("the loss target needs the ground-truth increment of each frame")
        g = geodesic_residual(xi, T_star.to(xi.dtype).expand(len(xi), 4, 4))
        return 0.5 * torch.einsum("bi,ij,bj->b", g, self.sigma_inv.to(g), g)


def make_target(name: str, target_cov: np.ndarray | None = None):
    if name in COMPONENTS:
        return Component(name)
    if name == "trans_norm":
        return TranslationNorm()
    if name == "rot_norm":
        return RotationNorm()
    if name == "loss":
        if target_cov is None:
            raise AvoXaiError("the loss target needs the checkpoint's target covariance")
        return FrameLoss(target_cov)
    raise AvoXaiError(f"unknown target {name!r}; choose one of {', '.join(TARGETS)}")


def target_name(target) -> str | None:
    """The name a target goes by in results and cache keys (None: an unnamed callable)."""
    return target if isinstance(target, str) else getattr(target, "name", None)


def resolve_target(target, target_cov: np.ndarray | None = None):
    """A target name (the CLI's) or a callable ``(xi (B, 6), T_star) -> (B,)`` (the API's)."""
    if isinstance(target, str):
        return make_target(target, target_cov)
    if not callable(target):
        raise AvoXaiError(f"a target is a name ({', '.join(TARGETS)}) or a callable, not {type(target).__name__}")
    return target
