"""Odometry metrics: the KITTI segment metric, ATE and 1-frame RPE.

The segment metric follows the KITTI devkit's ``evaluate_odometry.cpp`` as re-implemented by
kitti-odom-eval (``kitti_odometry.py``), whose numbers it reproduces:

- path distance of frame k: cumulative sum of the ground-truth position steps;
- start frames 0, 10, 20, ...; for each length L in 100, 200, ..., 800 m the end frame is the first
  frame whose distance exceeds ``dist[first] + L`` strictly; no such frame: no segment;
- ``E = inv(inv(P_f) P_l) @ (inv(G_f) G_l)``; ``t_err = |t_E| / L``;
  ``r_err = arccos(clip((trace(R_E) - 1) / 2, -1, 1)) / L`` (L nominal, not the driven distance);
- t_rel and r_rel are means over *all* segments of the sequence (lengths pooled), reported as
  ``100 * mean(t_err)`` % and ``mean(r_err)`` in deg/100 m (and, labelled, deg/m).

ATE is the RMSE of the position differences after alignment (metres). RPE compares consecutive
frames, ``inv(inv(G_k) G_k+1) @ inv(P_k) P_k+1``, and reports the *mean* translation norm (m) and
the mean rotation angle (deg), as kitti-odom-eval does.

Estimates that skip frames (kitti-odom-eval's "frame index + 12 numbers" files may start late or
leave frames out) are evaluated as kitti-odom-eval evaluates them: the segments are the devkit's
segments of the ground-truth path (distances and start frames from the ground truth), and one
counts only when the estimate has both its first and its last frame; alignment and ATE use the
frames the estimate has, the first of them taking the place of frame 0; RPE uses the pairs
(k, k+1) of which the estimate has both. The metrics say how many segments were skipped and how
many ground-truth frames the estimate lacks. Two deliberate differences where the estimate has
gaps (for one that only starts late the numbers are kitti-odom-eval's): kitti-odom-eval
re-expresses only the ground-truth frames the estimate has, so its distances jump across a gap,
where these come from the whole ground truth in one frame; and its RPE looks up frame k+1 of every
estimated k and fails on a gap, where this one skips those pairs.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from avo_xai.data.poses import read_pose_file
from avo_xai.errors import DataError
from avo_xai.evaluation.alignment import ALIGN_MODES, align_trajectory, as_pose_array

KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP = 10
_DEG = 180.0 / math.pi


@dataclass(frozen=True)
class SegmentError:
    """One KITTI segment: frames ``first_frame`` .. ``last_frame`` of nominal length ``length_m``.

    ``t_err`` is ``|t_E| / length`` (a fraction; x100 gives %), ``r_err`` is the rotation angle of
    E per metre in radians. Frames are positions in the ground-truth order.
    """

    first_frame: int
    last_frame: int
    length_m: float
    t_err: float
    r_err: float


@dataclass(frozen=True)
class LengthBreakdown:
    """Mean segment errors of one segment length (None when it has no segment)."""

    length_m: float
    n_segments: int
    t_rel_percent: float | None
    r_rel_deg_per_100m: float | None


@dataclass(frozen=True)
class OdometryMetrics:
    """The metrics of one estimated trajectory against its ground truth."""

    t_rel_percent: float | None
    r_rel_deg_per_100m: float | None
    r_rel_deg_per_m: float | None
    ate_rmse_m: float
    rpe_trans_m: float | None  # None where the estimate has no two consecutive frames
    rpe_rot_deg: float | None
    per_length: list[LengthBreakdown]
    n_segments: int
    n_frames: int  # ground-truth frames
    alignment: str
    path_length_m: float
    note: str | None = None
    segments: list[SegmentError] = field(default_factory=list, repr=False)
    n_segments_skipped: int = 0  # devkit segments whose first or last frame the estimate lacks
    n_missing_frames: int = 0  # ground-truth frames the estimate has no pose for
    n_rpe_pairs: int = 0  # consecutive frame pairs the RPE averages over

    @property
    def n_estimate_frames(self) -> int:
        return self.n_frames - self.n_missing_frames

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (plain floats, None for missing values, no NaN, no segment list)."""
        return {
            "t_rel_percent": self.t_rel_percent,
            "r_rel_deg_per_100m": self.r_rel_deg_per_100m,
            "r_rel_deg_per_m": self.r_rel_deg_per_m,
            "ate_rmse_m": self.ate_rmse_m,
            "rpe_trans_m": self.rpe_trans_m,
            "rpe_rot_deg": self.rpe_rot_deg,
            "per_length": [
                {"length_m": b.length_m, "n_segments": b.n_segments,
                 "t_rel_percent": b.t_rel_percent, "r_rel_deg_per_100m": b.r_rel_deg_per_100m}
                for b in self.per_length
            ],
            "n_segments": self.n_segments,
            "n_segments_skipped": self.n_segments_skipped,
            "n_frames": self.n_frames,
            "n_estimate_frames": self.n_estimate_frames,
            "n_missing_frames": self.n_missing_frames,
            "n_rpe_pairs": self.n_rpe_pairs,
            "alignment": self.alignment,
            "path_length_m": self.path_length_m,
            "note": self.note,
        }


def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Path distance of every frame from frame 0 (cumulative position steps), metres."""
    positions = as_pose_array(poses)[:, :3, 3]
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def rotation_angle(transforms: np.ndarray) -> np.ndarray:
    """The devkit's rotation angle of (..., 4, 4) or (..., 3, 3) matrices, radians.

    ``arccos`` of ``(trace - 1) / 2`` clipped to [-1, 1], exactly as the devkit computes it.
    """
    trace = np.trace(transforms[..., :3, :3], axis1=-2, axis2=-1)
    return np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0))


def devkit_segments(gt: np.ndarray, lengths: Sequence[float] = KITTI_LENGTHS,
                    step: int = KITTI_STEP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The devkit's segments of the ground-truth path: ``(first, last, length)`` arrays, by start
    frame (0, step, 2 step, ...), then by length; a length the rest of the path does not reach
    has no segment."""
    if step < 1 or any(not length > 0 for length in lengths):
        raise ValueError(f"step must be >= 1 and lengths positive, got {step} and {lengths}")
    dist = trajectory_distances(gt)
    firsts, lasts, seg_lengths = [], [], []
    for first in range(0, len(dist), step):
        for length in lengths:
            # dist is non-decreasing: the first index with dist > target is the end frame.
            last = int(np.searchsorted(dist, dist[first] + length, side="right"))
            if last < len(dist):
                firsts.append(first)
                lasts.append(last)
                seg_lengths.append(float(length))
    return (np.asarray(firsts, dtype=np.int64), np.asarray(lasts, dtype=np.int64),
            np.asarray(seg_lengths, dtype=np.float64))


def _frame_positions(frames, n_gt: int, n_est: int) -> np.ndarray:
    """Validated ground-truth positions of the estimated poses (None: 0..n_gt-1)."""
    if frames is None:
        if n_est != n_gt:
            raise ValueError(f"one estimated pose per ground-truth pose is needed without frames, got "
                             f"{n_est} and {n_gt}")
        return np.arange(n_gt)
    frames = np.asarray(frames, dtype=np.int64)
    if frames.shape != (n_est,):
        raise ValueError(f"frames must name one ground-truth frame per estimated pose, got shape "
                         f"{frames.shape} for {n_est} poses")
    if n_est and (frames[0] < 0 or frames[-1] >= n_gt or np.any(np.diff(frames) <= 0)):
        raise ValueError(f"frames must be increasing ground-truth positions in 0..{n_gt - 1}")
    return frames


def segment_errors(gt: np.ndarray, est: np.ndarray, lengths: Sequence[float] = KITTI_LENGTHS,
                   step: int = KITTI_STEP, frames: Sequence[int] | np.ndarray | None = None
                   ) -> list[SegmentError]:
    """The KITTI segments of ``est`` against ``gt``.

    Without ``frames`` the estimate has every frame (frame k against frame k). With ``frames``
    (increasing ground-truth positions, one per estimated pose) the estimate may skip frames:
    the segments are still those of the whole ground-truth path, and only those whose first and
    last frames the estimate has are evaluated (kitti-odom-eval's rule). Records come in the
    devkit's order: by start frame, then by length.
    """
    gt = as_pose_array(gt)
    est = as_pose_array(est)
    frames = _frame_positions(frames, len(gt), len(est))
    f, l_, seg_len = devkit_segments(gt, lengths, step)
    slot = np.full(len(gt), -1, dtype=np.int64)  # ground-truth position -> row of est
    slot[frames] = np.arange(len(frames))
    keep = (slot[f] >= 0) & (slot[l_] >= 0)
    f, l_, seg_len = f[keep], l_[keep], seg_len[keep]
    if not len(f):
        return []
    delta_gt = np.linalg.inv(gt[f]) @ gt[l_]
    delta_est = np.linalg.inv(est[slot[f]]) @ est[slot[l_]]
    error = np.linalg.inv(delta_est) @ delta_gt
    t_norm = np.linalg.norm(error[:, :3, 3], axis=1)
    angle = rotation_angle(error)
    t_err = t_norm / seg_len
    r_err = angle / seg_len
    return [SegmentError(int(a), int(b), float(c), float(d), float(e))
            for a, b, c, d, e in zip(f, l_, seg_len, t_err, r_err)]


def mean_segment_errors(segments: Sequence[SegmentError]) -> tuple[float | None, float | None]:
    """``(t_rel %, r_rel deg/100 m)``: means over all given segments (pool sequences by passing
    their segments together, as the devkit's summary does); ``(None, None)`` without segments."""
    if not segments:
        return None, None
    t_mean = float(np.mean([s.t_err for s in segments]))
    r_mean = float(np.mean([s.r_err for s in segments]))
    return 100.0 * t_mean, 100.0 * _DEG * r_mean


def per_length_errors(segments: Sequence[SegmentError],
                      lengths: Sequence[float] = KITTI_LENGTHS) -> list[LengthBreakdown]:
    """Mean errors for each segment length (kitti-odom-eval's per-length averages)."""
    out = []
    for length in lengths:
        chosen = [s for s in segments if s.length_m == float(length)]
        t_rel, r_rel = mean_segment_errors(chosen)
        out.append(LengthBreakdown(float(length), len(chosen), t_rel, r_rel))
    return out


def absolute_trajectory_error(gt: np.ndarray, est: np.ndarray) -> float:
    """RMSE of the position differences of already aligned trajectories, metres."""
    diff = as_pose_array(gt)[:, :3, 3] - as_pose_array(est)[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


def relative_pose_error(gt: np.ndarray, est: np.ndarray,
                        pairs: np.ndarray | None = None) -> tuple[float, float]:
    """1-frame RPE: mean translation error (m) and mean rotation error (deg) of frame steps.

    ``gt`` and ``est`` hold the same frames; ``pairs`` (row indices k whose row k+1 is the next
    frame) restricts the steps to those, for estimates that skip frames (default: every k)."""
    gt = as_pose_array(gt)
    est = as_pose_array(est)
    if len(gt) < 2:
        raise ValueError("relative_pose_error needs at least two poses")
    k = np.arange(len(gt) - 1) if pairs is None else np.asarray(pairs, dtype=np.int64)
    if not len(k):
        raise ValueError("relative_pose_error needs at least one pair of consecutive frames")
    step_gt = np.linalg.inv(gt[k]) @ gt[k + 1]
    step_est = np.linalg.inv(est[k]) @ est[k + 1]
    error = np.linalg.inv(step_gt) @ step_est
    trans = float(np.mean(np.linalg.norm(error[:, :3, 3], axis=1)))
    rot = float(np.mean(rotation_angle(error))) * _DEG
    return trans, rot


def evaluate_odometry(gt_poses: np.ndarray, est_poses: np.ndarray, align: str = "none",
                      lengths: Sequence[float] = KITTI_LENGTHS, step: int = KITTI_STEP,
                      frames: Sequence[int] | np.ndarray | None = None) -> OdometryMetrics:
    """All metrics of ``est_poses`` against ``gt_poses``.

    Without ``frames`` the estimate has one pose per ground-truth frame (frame k against frame
    k). With ``frames`` (increasing positions in ``gt_poses``, one per estimated pose) it may
    skip frames: see the module docstring for how each metric treats the missing ones.

    The estimate is aligned first (``align`` in none|scale|6dof|7dof, see :mod:`.alignment`;
    "none" still puts its first pose on the ground truth's, as kitti-odom-eval does), then the
    segment metric, ATE and RPE are computed on the aligned estimate.
    """
    if align not in ALIGN_MODES:
        raise ValueError(f"unknown alignment {align!r}; choose one of {', '.join(ALIGN_MODES)}")
    gt = as_pose_array(gt_poses)
    est = as_pose_array(est_poses)
    if frames is None and len(est) != len(gt):
        raise DataError(f"the estimate has {len(est)} poses but the ground truth {len(gt)}; "
                        "give one estimated pose per ground-truth frame")
    if len(gt) < 2 or len(est) < 2:
        raise DataError(f"the trajectory has {min(len(gt), len(est))} pose; the metrics need at "
                        "least two frames")
    if not (np.all(np.isfinite(gt)) and np.all(np.isfinite(est))):
        raise DataError("the poses hold NaN or infinite values; fix or remove those poses")
    frames = _frame_positions(frames, len(gt), len(est))
    gt_have = gt[frames]  # the ground truth of the frames the estimate has
    aligned = align_trajectory(gt_have, est, align)
    # kitti-odom-eval measures path distances on the ground truth seen from the estimate's first
    # pose; the segment errors do not depend on that common frame, the end-frame choice could
    # (by rounding). Distances come from every ground-truth frame, estimated or not.
    first_inv = np.linalg.inv(gt[frames[0]])
    gt_rel = first_inv @ gt
    devkit_total = len(devkit_segments(gt_rel, lengths, step)[0])
    segments = segment_errors(gt_rel, first_inv @ aligned, lengths=lengths, step=step, frames=frames)
    t_rel, r_rel = mean_segment_errors(segments)
    path_length = float(trajectory_distances(gt_rel)[-1])
    note = None
    if not devkit_total:
        note = (f"the ground-truth path is {path_length:.1f} m long, not longer than the shortest "
                f"segment length ({min(lengths):g} m): the KITTI t_rel/r_rel are undefined")
    elif not segments:
        note = (f"the estimate lacks the first or the last frame of every one of the {devkit_total} "
                "KITTI segments: t_rel/r_rel are undefined")
    pairs = np.flatnonzero(np.diff(frames) == 1)  # rows k whose row k+1 is the next frame
    if len(pairs):
        rpe_trans, rpe_rot = relative_pose_error(gt_have, aligned, pairs)
    else:
        rpe_trans = rpe_rot = None
        note = ((note + "; ") if note else "") + ("the estimate has no two consecutive frames: "
                                                  "the RPE is undefined")
    return OdometryMetrics(
        t_rel_percent=t_rel,
        r_rel_deg_per_100m=r_rel,
        r_rel_deg_per_m=None if r_rel is None else r_rel / 100.0,
        ate_rmse_m=absolute_trajectory_error(gt_have, aligned),
        rpe_trans_m=rpe_trans,
        rpe_rot_deg=rpe_rot,
        per_length=per_length_errors(segments, lengths),
        n_segments=len(segments),
        n_frames=len(gt),
        alignment=align,
        path_length_m=path_length,
        note=note,
        segments=segments,
        n_segments_skipped=devkit_total - len(segments),
        n_missing_frames=len(gt) - len(frames),
        n_rpe_pairs=len(pairs),
    )


def evaluate_pose_files(gt_path: str | os.PathLike, est_path: str | os.PathLike,
                        align: str = "none", lengths: Sequence[float] = KITTI_LENGTHS,
                        step: int = KITTI_STEP) -> OdometryMetrics:
    """Metrics of a KITTI pose file against a ground-truth pose file.

    The estimate may use 12 numbers a line (line k is frame k; it must then cover every
    ground-truth frame) or kitti-odom-eval's "frame index + 12 numbers" form (lines in any order),
    which may start late or skip frames: its frames are matched to the ground truth by index and
    the metrics skip what it lacks (see :func:`evaluate_odometry`).
    """
    gt_file = read_pose_file(gt_path)
    est_file = read_pose_file(est_path)
    if not est_file.indexed and len(est_file) < len(gt_file):
        raise DataError(f"{est_file.path} has {len(est_file)} poses but the ground truth "
                        f"{gt_file.path} has {len(gt_file)}; a file of 12 numbers a line needs a pose "
                        "for every ground-truth frame: give the full trajectory, or write each "
                        "line as 'frame index + 12 numbers' to evaluate the frames it has")
    gt_order = np.argsort(gt_file.indices, kind="stable")
    gt_indices = gt_file.indices[gt_order]
    unknown = np.setdiff1d(est_file.indices, gt_indices)
    if len(unknown):
        raise DataError(f"{est_file.path} has frame index {int(unknown[0])} (and "
                        f"{len(unknown) - 1} more) not in the ground truth {gt_file.path} "
                        f"(frames {int(gt_indices[0])}..{int(gt_indices[-1])}); estimate only "
                        "the ground-truth frames, or give the matching ground-truth file")
    if len(est_file) < 2:
        raise DataError(f"{est_file.path} has {len(est_file)} pose; the metrics need at least two "
                        "estimated frames")
    est_order = np.argsort(est_file.indices, kind="stable")
    # positions in the ground-truth order of the estimated frames (all known, checked above)
    frames = np.searchsorted(gt_indices, est_file.indices[est_order])
    return evaluate_odometry(gt_file.poses[gt_order], est_file.poses[est_order], align=align,
                             lengths=lengths, step=step, frames=frames)
