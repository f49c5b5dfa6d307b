"""KITTI pose files: 12 numbers a line (row-major 3x4, camera to world), or kitti-odom-eval's
"frame index + 12 numbers" form in which frames are keyed by their index."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avo_xai._fs import atomic_file
from avo_xai.errors import DataError

#: How far a pose's rotation part may be from a rotation: max |R^T R - I| and |det R - 1|.
#: KITTI files print 7 significant digits, so their rotations are orthonormal only to about 1e-6
#: (the ground truth of 00-10 and ORB-SLAM2/S-PTAM estimates: at most 8e-7); 1e-3 accepts such
#: rounding by a wide margin and refuses anything that is not a rotation (a scaled diagonal, a
#: reflection, a zero row), which would otherwise give wrong errors without a word.
ROTATION_TOLERANCE = 1e-3


@dataclass(frozen=True)
class PoseFile:
    """Poses read from one file: ``poses[k]`` is the 4x4 camera-to-world pose of frame
    ``indices[k]``; ``indexed`` tells whether the file carried explicit frame indices."""

    path: Path
    poses: np.ndarray  # (N, 4, 4) float64
    indices: np.ndarray  # (N,) int64
    indexed: bool

    def __len__(self) -> int:
        return len(self.poses)

    def as_dict(self) -> dict[int, np.ndarray]:
        return {int(i): p for i, p in zip(self.indices, self.poses)}


def read_pose_file(path: str | os.PathLike) -> PoseFile:
    """Read a KITTI pose file; a malformed line (not 12 or 13 numbers, NaN or infinity, a
    rotation part that is not a rotation) raises :class:`DataError` naming its number."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"pose file {path} does not exist; give the path of a KITTI pose file "
                        "(12 numbers a line, or a frame index followed by 12 numbers)")
    poses: list[np.ndarray] = []
    indices: list[int] = []
    linenos: list[int] = []
    indexed: bool | None = None
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            fields = line.split()
            if not fields:
                continue
            try:
                values = [float(v) for v in fields]
            except ValueError:
                raise DataError(f"{path}:{lineno}: not a number in {line.strip()[:60]!r}; "
                                "each line must hold 12 numbers (or an index and 12)") from None
            if len(values) not in (12, 13):
                raise DataError(f"{path}:{lineno}: {len(values)} numbers; a KITTI pose line has 12 "
                                "(row-major 3x4) or 13 (frame index first)")
            this_indexed = len(values) == 13
            if indexed is None:
                indexed = this_indexed
            elif indexed != this_indexed:
                raise DataError(f"{path}:{lineno}: mixes lines with and without frame indices; "
                                "use one form throughout the file")
            if not np.all(np.isfinite(values)):
                raise DataError(f"{path}:{lineno}: NaN or infinite value; fix or remove that pose")
            if this_indexed:
                if values[0] != int(values[0]) or values[0] < 0:
                    raise DataError(f"{path}:{lineno}: frame index {values[0]!r} is not a "
                                    "non-negative integer")
                indices.append(int(values[0]))
                values = values[1:]
            else:
                indices.append(len(poses))
            pose = np.eye(4)
            pose[:3, :4] = np.asarray(values).reshape(3, 4)
            poses.append(pose)
            linenos.append(lineno)
    if not poses:
        raise DataError(f"pose file {path} is empty; it must hold one pose a line")
    _check_rotations(path, np.stack(poses), linenos)
    idx = np.asarray(indices, dtype=np.int64)
    if len(np.unique(idx)) != len(idx):
        dup = int(idx[np.argmax(np.bincount(idx))])
        raise DataError(f"{path}: frame index {dup} appears more than once; keep one pose a frame")
    return PoseFile(path=path, poses=np.stack(poses), indices=idx, indexed=bool(indexed))


def _check_rotations(path: Path, poses: np.ndarray, linenos: list[int]) -> None:
    """Refuse the first pose whose 3x3 part is not a rotation (orthonormal, det +1) within
    :data:`ROTATION_TOLERANCE`, naming its line."""
    R = poses[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((ortho > ROTATION_TOLERANCE) | (np.abs(det - 1.0) > ROTATION_TOLERANCE))
    if not bad.size:
        return
    k = int(bad[0])
    where = f"{path}:{linenos[k]}"
    more = f" ({bad.size} such lines in all)" if bad.size > 1 else ""
    fix = ("a line holds [R | t] row-major, R a rotation (orthonormal, det +1); fix or remove "
           "that pose")
    if not np.any(R[k]):
        raise DataError(f"{where}: the rotation part is all zeros{more}; {fix}")
    what = "a reflection" if det[k] < 0 else "not a rotation"
    raise DataError(f"{where}: the rotation part is {what} (max |R^T R - I| = {ortho[k]:.3g}, "
                    f"det {det[k]:.4g}; tolerance {ROTATION_TOLERANCE:g}){more}; {fix}")


def write_pose_file(path: str | os.PathLike, poses: np.ndarray,
                    indices: np.ndarray | None = None) -> Path:
    """Write (N, 4, 4) or (N, 3, 4) poses in KITTI form (with leading indices when given)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"poses must be (N, 4, 4) or (N, 3, 4), got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise DataError(f"refusing to write {path}: the trajectory holds NaN or infinite values")
    rows = poses[:, :3, :4].reshape(len(poses), 12)
    path = Path(path)
    with atomic_file(path) as fh:
        for k, row in enumerate(rows):
            prefix = f"{int(indices[k])} " if indices is not None else ""
            fh.write(prefix + " ".join(f"{v:.9e}" for v in row) + "\n")
    return path
