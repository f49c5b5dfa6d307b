"""The paper's loss (section 3.4): L = 1/2 g^T Sigma^-1 g with g = log(exp(xi) inv(T*)).

Sigma is the empirical covariance of the training targets log(T*); per-frame values of L are
the "frame-to-frame loss" that the loss-trace analysis plots.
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


class PaperLoss(nn.Module):
    """Per-frame loss 1/2 g^T Sigma^-1 g (reduction is the caller's)."""

    def __init__(self, target_cov: np.ndarray) -> None:
        super().__init__()
        cov = np.asarray(target_cov, dtype=np.float64)
        # a tiny ridge keeps Sigma invertible on degenerate data (e.g. a planar test world)
        cov = cov + np.eye(6) * 1e-12 * max(np.trace(cov), 1e-12)
        self.register_buffer("sigma_inv", torch.as_tensor(np.linalg.inv(cov), dtype=torch.float32))

    def forward(self, xi: torch.Tensor, T_star: torch.Tensor) -> torch.Tensor:
        g = geodesic_residual(xi, T_star.to(xi.dtype))
        return 0.5 * torch.einsum("...i,ij,...j->...", g, self.sigma_inv.to(g.dtype), g)
