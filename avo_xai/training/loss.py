"""The paper's loss (section 3.4): L = 1/2 g^T Sigma^-1 g with g = log(exp(xi) inv(T*)).

Sigma is the empirical covariance of the training targets log(T*); per-frame values of L are
the "frame-to-frame loss" that the loss-trace analysis plots. ``LearnedAxisWeights`` is a
training-only variant that also learns how precisely each axis can be read.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from avo_xai.geometry import se3_compose, se3_exp, se3_inverse, se3_log


def target_statistics(targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and unbiased covariance (1/(N-1)) of (N, 6) targets, in float64."""
    targets = np.asarray(targets, dtype=np.float64)
    if len(targets) < 2:
        raise ValueError("need at least two targets for a covariance")
    return targets.mean(axis=0), np.cov(targets, rowvar=False, ddof=1)


def geodesic_residual(xi: torch.Tensor, T_star: torch.Tensor) -> torch.Tensor:
    """g = log(exp(xi) inv(T*)): (…, 6) residual between prediction and ground truth."""
    return se3_log(se3_compose(se3_exp(xi), se3_inverse(T_star)))


def _ridged(target_cov: np.ndarray) -> np.ndarray:
    cov = np.asarray(target_cov, dtype=np.float64)
    # a tiny ridge keeps Sigma invertible on degenerate data (e.g. a planar test world)
    return cov + np.eye(6) * 1e-12 * max(np.trace(cov), 1e-12)


class PaperLoss(nn.Module):
    """Per-frame loss 1/2 g^T Sigma^-1 g (reduction is the caller's)."""

    def __init__(self, target_cov: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("sigma_inv", torch.as_tensor(np.linalg.inv(_ridged(target_cov)), dtype=torch.float32))

    def forward(self, xi: torch.Tensor, T_star: torch.Tensor) -> torch.Tensor:
        g = geodesic_residual(xi, T_star.to(xi.dtype))
        return 0.5 * torch.einsum("...i,ij,...j->...", g, self.sigma_inv.to(g.dtype), g)

    def per_axis(self, xi: torch.Tensor, T_star: torch.Tensor) -> torch.Tensor:
        """(…, 6) shares 1/2 g_i (Sigma^-1 g)_i of the loss, x y z rx ry rz; they sum to it.

        Which axes a model's loss is made of: mostly those it cannot read, once it is trained.
        """
        g = geodesic_residual(xi, T_star.to(xi.dtype))
        return 0.5 * g * (g @ self.sigma_inv.to(g.dtype).T)


class LearnedAxisWeights(nn.Module):
    """The paper's loss with a learned precision per whitened axis (training only).

    Per frame, 1/2 sum_i (exp(-s_i) u_i^2 + s_i) with u = L^-1 g and Sigma = L L^T: a Gaussian
    likelihood whose per-axis variances exp(s_i) are learned, as in Kendall and Cipolla's
    homoscedastic weighting of pose losses (CVPR 2017). With s = 0 it is the paper's loss.

    Why: Sigma balances the axes by how much each one moves, so the whitened loss of a trained
    model is mostly road vibration (sway, bounce, roll) that no frame pair shows, while yaw and
    speed, which make the trajectory, are a few percent of it. The learned variances settle at
    each axis's residual error, which moves the weight to the axes that can be read.
    """

    def __init__(self, target_cov: np.ndarray) -> None:
        super().__init__()
        chol = np.linalg.cholesky(_ridged(target_cov))
        self.register_buffer("whiten", torch.as_tensor(np.linalg.inv(chol), dtype=torch.float32))
        self.log_var = nn.Parameter(torch.zeros(6))

    def forward(self, xi: torch.Tensor, T_star: torch.Tensor) -> torch.Tensor:
        g = geodesic_residual(xi, T_star.to(xi.dtype))
        u = g @ self.whiten.to(g.dtype).T
        s = self.log_var.to(g.dtype)
        return 0.5 * (torch.exp(-s) * u * u + s).sum(-1)

    def axis_scales(self) -> list[float]:
        """The learned residual std of each whitened axis (x, y, z, rx, ry, rz), in target stds."""
        return [round(float(v), 5) for v in torch.exp(0.5 * self.log_var.detach())]


LOSS_WEIGHTINGS = ("paper", "learned")


def training_criterion(weighting: str, target_cov: np.ndarray) -> nn.Module:
    """The loss a run trains on: the paper's, or the paper's with learned axis weights."""
    if weighting == "paper":
        return PaperLoss(target_cov)
    if weighting == "learned":
        return LearnedAxisWeights(target_cov)
    raise ValueError(f"unknown loss weighting {weighting!r}; choose one of {LOSS_WEIGHTINGS}")
