"""Trajectory alignment before the odometry metrics, with kitti-odom-eval's options.

kitti-odom-eval (Huangying-Zhan/kitti-odom-eval, ``kitti_odometry.py``, ``eval``) re-expresses
both trajectories relative to their first pose, then optionally aligns the estimate to the ground
truth using the *positions* of all frames:

- ``none``:  first-frame alignment only (the estimate's first pose is put on the ground truth's);
- ``scale``: plus the least-squares scale ``s = sum(x.y) / sum(x.x)`` of the first-frame-relative
  positions, applied to the estimated positions only (rotations are untouched);
- ``6dof``:  a rigid Umeyama fit (R, t) of the positions, applied to the whole poses;
- ``7dof``:  a similarity Umeyama fit (s, R, t): positions scaled by s, then the whole poses moved
  by (R, t).

For 6dof/7dof the fit is made on the positions as given, as evo does. kitti-odom-eval fits after
the first-frame re-expression, which yields the same aligned trajectory in exact arithmetic
(Umeyama is equivariant under rigid motions) but not in floating point when a file's first
rotation is not exactly orthonormal (KITTI 00's ground truth has 0.9999999 on its diagonal): the
direct fit reproduces evo's published APE to 1e-15, the re-expressed one only to 3e-6.

Poses are 4x4 camera-to-world matrices (KITTI convention), float64.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from avo_xai.errors import DataError

ALIGN_MODES: tuple[str, ...] = ("none", "scale", "6dof", "7dof")


class SimilarityTransform(NamedTuple):
    """``y = scale * rotation @ x + translation``; unpacks as ``(R, t, s)``."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    scale: float


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> SimilarityTransform:
    """Least-squares (s,) R, t minimising ``sum |dst_i - (s R src_i + t)|^2`` (Umeyama 1991).

    ``src`` and ``dst`` are (N, 3) corresponding points. R is a proper rotation (det +1) even when
    the best orthogonal fit would be a reflection; without ``with_scale`` the scale is 1.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 1:
        raise ValueError(f"umeyama needs two (N, 3) point sets of one shape, got {src.shape} "
                         f"and {dst.shape}")
    mean_src = src.mean(axis=0)
    mean_dst = dst.mean(axis=0)
    src_c = src - mean_src
    dst_c = dst - mean_dst
    n = len(src)
    covariance = dst_c.T @ src_c / n  # Sigma_xy of the paper, eq. 38
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        sign[2] = -1.0  # eq. 43: keep a right-handed frame
    rotation = (u * sign) @ vt
    scale = 1.0
    if with_scale:
        variance_src = float(np.sum(src_c * src_c)) / n
        if not variance_src > 0.0:
            raise DataError("cannot estimate the alignment scale: all estimated positions are "
                            "identical; check the estimate file or use --align none/6dof")
        scale = float(np.sum(singular * sign)) / variance_src
    translation = mean_dst - scale * rotation @ mean_src
    return SimilarityTransform(rotation, translation, scale)


def least_squares_scale(src: np.ndarray, dst: np.ndarray) -> float:
    """The scale s minimising ``sum |dst_i - s src_i|^2`` (no rotation, no translation)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    denominator = float(np.sum(src * src))
    if not denominator > 0.0:
        raise DataError("cannot estimate the alignment scale: the estimated positions never leave "
                        "the first frame; check the estimate file or use --align none")
    return float(np.sum(src * dst)) / denominator


def relative_to_first(poses: np.ndarray) -> np.ndarray:
    """``inv(P_0) @ P_k`` for every k: the trajectory seen from its first pose."""
    poses = as_pose_array(poses)
    return np.linalg.inv(poses[0]) @ poses


def apply_similarity(poses: np.ndarray, transform: SimilarityTransform) -> np.ndarray:
    """Move whole poses by a similarity: position ``s R p + t``, orientation ``R R_k``."""
    poses = as_pose_array(poses).copy()
    rotation, translation, scale = transform
    poses[:, :3, 3] = scale * poses[:, :3, 3] @ rotation.T + translation
    poses[:, :3, :3] = rotation @ poses[:, :3, :3]
    return poses


def align_trajectory(gt: np.ndarray, est: np.ndarray, mode: str = "none") -> np.ndarray:
    """The estimate aligned to the ground truth (see the module docstring for the modes).

    The result lies in the ground-truth frame, so that it can be compared with ``gt`` directly:
    for none/scale the first-frame-relative estimate is mapped back with ``G_0``. Returns
    (N, 4, 4) float64.
    """
    if mode not in ALIGN_MODES:
        raise ValueError(f"unknown alignment {mode!r}; choose one of {', '.join(ALIGN_MODES)}")
    gt = as_pose_array(gt)
    est = as_pose_array(est)
    if len(gt) != len(est):
        raise ValueError(f"alignment needs one estimated pose per ground-truth pose, got "
                         f"{len(est)} and {len(gt)}")
    if mode in ("6dof", "7dof"):
        fit = umeyama(est[:, :3, 3], gt[:, :3, 3], with_scale=mode == "7dof")
        return apply_similarity(est, fit)
    gt_rel = relative_to_first(gt)
    est_rel = relative_to_first(est)
    if mode == "scale":
        est_rel[:, :3, 3] *= least_squares_scale(est_rel[:, :3, 3], gt_rel[:, :3, 3])
    return gt[0] @ est_rel


def as_pose_array(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) or (N, 3, 4) poses as a fresh (N, 4, 4) float64 array."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)) or len(poses) == 0:
        raise ValueError(f"poses must be a non-empty (N, 4, 4) or (N, 3, 4) array, got "
                         f"{poses.shape}")
    out = np.tile(np.eye(4), (len(poses), 1, 1))
    out[:, :3, :4] = poses[:, :3, :4]
    return out
