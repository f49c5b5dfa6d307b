"""Absolute poses <-> frame-to-frame increments.

The relative target of frame t is T*_t = inv(P_{t-1}) P_t; integrating increments from a start
pose inverts that. The time axis is the one before the (4, 4) matrix axes, so ``(N, 4, 4)``
trajectories (and batches of them, ``(..., N, 4, 4)``) are accepted. numpy in, float64 numpy
out; torch in, torch out (same dtype and device, differentiable), as in :mod:`.se3`.
"""

from __future__ import annotations

import torch

from avo_xai.geometry.se3 import (
    ArrayT,
    _check_shape,
    array_api,
    se3_compose,
    se3_exp,
    se3_inverse,
    se3_log,
)


def _check_sequence(x: torch.Tensor, tail: tuple[int, ...], name: str) -> None:
    _check_shape(x, tail, name)
    if x.dim() < len(tail) + 1:
        raise ValueError(f"{name} needs a time axis before the last {len(tail)} axes, "
                         f"got shape {tuple(x.shape)}")


@array_api
def relative_poses(poses: ArrayT) -> ArrayT:
    """(..., N, 4, 4) absolute poses to the (..., N-1, 4, 4) increments inv(P_{t-1}) P_t."""
    _check_sequence(poses, (4, 4), "poses")
    return se3_compose(se3_inverse(poses[..., :-1, :, :]), poses[..., 1:, :, :])


@array_api
def integrate_increments(increments: ArrayT, start: ArrayT | None = None) -> ArrayT:
    """(..., N, 4, 4) increments to (..., N+1, 4, 4) poses: P_0 = start (identity when None),
    P_t = P_{t-1} T_t."""
    _check_sequence(increments, (4, 4), "increments")
    batch = increments.shape[:-3]
    if start is None:
        start = torch.eye(4, dtype=increments.dtype, device=increments.device)
    else:
        _check_shape(start, (4, 4), "start")
    batch = torch.broadcast_shapes(batch, start.shape[:-2])
    current = start.expand(*batch, 4, 4)
    poses = [current]
    for step in increments.expand(*batch, *increments.shape[-3:]).unbind(-3):
        current = current @ step
        poses.append(current)
    return torch.stack(poses, dim=-3)


@array_api
def targets_from_poses(poses: ArrayT) -> ArrayT:
    """(..., N, 4, 4) absolute poses to (..., N-1, 6) twists log(inv(P_{t-1}) P_t)."""
    return se3_log(relative_poses(poses))


@array_api
def integrate_xi(xi: ArrayT, start: ArrayT | None = None) -> ArrayT:
    """(..., N, 6) twists to (..., N+1, 4, 4) poses by integrating exp(xi_t) from start."""
    _check_sequence(xi, (6,), "xi")
    return integrate_increments(se3_exp(xi), start)


@array_api
def mirror_poses(poses: ArrayT) -> ArrayT:
    """(..., 4, 4) poses or increments of the left-right mirror-image drive: M P M with
    M = diag(-1, 1, 1, 1), the camera's x axis flipped. It is what mirroring every frame about
    the vertical image axis shows (exactly so when the principal point is at the image centre);
    a twist maps as xi * (-1, 1, 1, 1, -1, -1)."""
    _check_shape(poses, (4, 4), "poses")
    m = torch.ones(4, dtype=poses.dtype, device=poses.device)
    m[0] = -1
    return poses * m[:, None] * m[None, :]


__all__ = ["integrate_increments", "integrate_xi", "mirror_poses", "relative_poses", "targets_from_poses"]
