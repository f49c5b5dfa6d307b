"""KITTI odometry reader.

Layout: ``ROOT/sequences/NN/image_{0,1,2,3}/000000.png ...``, ``ROOT/sequences/NN/calib.txt``,
``ROOT/sequences/NN/times.txt`` and ``ROOT/poses/NN.txt`` (12 numbers a line, or
kitti-odom-eval's "frame index + 12 numbers"). Other folders of numbered images beside the
cameras (the synthetic generator's ``semantic/`` and ``dynamic/``) are "auxiliary" folders.
Sequences without poses (KITTI 11-21) load for inference and say that they have no ground truth.

Everything is read lazily: opening a sequence lists its folders; images are read on each request
and never cached; poses, times and calibration are read once, when first asked for.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from avo_xai.data import frames as _frames
from avo_xai.data.poses import read_pose_file
from avo_xai.errors import DataError

#: Environment variable naming the KITTI root when no ``--kitti-root`` is given.
KITTI_ROOT_ENV = "AVO_XAI_KITTI_ROOT"

#: Default camera preference: colour left, gray left, colour right, gray right.
CAMERA_PREFERENCE = ("image_2", "image_0", "image_3", "image_1")

#: What KITTI's camera folders hold: image_0/1 the gray stereo pair, image_2/3 the colour pair.
_CAMERA_KIND = {"image_0": "gray", "image_1": "gray", "image_2": "colour", "image_3": "colour"}

_HINT_ROOT = (f"pass --kitti-root (or set {KITTI_ROOT_ENV}) to the folder that holds sequences/ "
              "and poses/")


def resolve_kitti_root(cli_value: str | os.PathLike | None) -> Path | None:
    """The KITTI root to use: the CLI value, else ``$AVO_XAI_KITTI_ROOT``, else ``None``
    (callers then fall back to the built-in synthetic data and say so)."""
    if cli_value is not None and str(cli_value).strip():
        return Path(cli_value).expanduser()
    env = os.environ.get(KITTI_ROOT_ENV, "").strip()
    return Path(env).expanduser() if env else None


def normalise_sequence_id(seq: int | str) -> str:
    """``6``, ``"6"`` and ``"06"`` -> ``"06"`` (KITTI's two-digit sequence names)."""
    text = str(seq).strip()
    if isinstance(seq, bool) or not text.isdigit():
        raise DataError(f"sequence {seq!r} is not a sequence number; give one like 06 or 6")
    return f"{int(text):02d}"


def _camera_name(camera: int | str) -> str:
    text = str(camera).strip()
    if text.isdigit():
        return f"image_{int(text)}"
    if len(text) >= 2 and text[0] in "Pp" and text[1:].isdigit():
        return f"image_{int(text[1:])}"
    return text


# --------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class Calibration:
    """Projection matrices of a sequence's ``calib.txt``.

    ``P["Pk"]`` is camera k's rectified (3, 4) projection (camera 0 coordinates to pixels);
    ``Tr`` the (4, 4) velodyne-to-camera-0 transform where the file has one. ``extra`` keeps any
    other numeric rows as flat arrays.
    """

    P: dict[str, np.ndarray]
    Tr: np.ndarray | None = None
    path: Path | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def _key(self, camera: int | str) -> str:
        name = _camera_name(camera)
        key = "P" + name[len("image_"):] if name.startswith("image_") else name
        if key not in self.P:
            where = self.path if self.path is not None else "the calibration"
            raise DataError(f"{where} has no {key} row for camera {name} (rows present: "
                            f"{', '.join(sorted(self.P)) or 'none'}); use one of those cameras "
                            "or add the row")
        return key

    def projection(self, camera: int | str) -> np.ndarray:
        """The (3, 4) projection of ``"image_k"`` (also accepts ``k`` or ``"Pk"``)."""
        return self.P[self._key(camera)].copy()

    def K(self, camera: int | str) -> np.ndarray:
        """The 3x3 intrinsics of ``"image_k"``: ``P_k[:, :3]`` (KITTI's P are rectified)."""
        return self.P[self._key(camera)][:, :3].copy()

    def baseline(self, camera: int | str) -> float:
        """Distance in metres along x from camera 0 to ``camera``: ``-P_k[0, 3] / fx``."""
        p = self.P[self._key(camera)]
        return float(-p[0, 3] / p[0, 0])

    def scaled(self, sx: float, sy: float) -> Calibration:
        """The calibration of images resized by ``sx`` in width and ``sy`` in height.

        Pixel centres are aligned as cv2.resize aligns them: ``u' = sx * u + (sx - 1) / 2``, so
        ``fx' = sx fx`` and ``cx' = sx (cx + 0.5) - 0.5`` (likewise for y). ``Tr`` is unchanged.
        """
        if sx <= 0 or sy <= 0:
            raise ValueError(f"scale factors must be positive, got sx={sx}, sy={sy}")
        scale = np.array([[sx, 0.0, (sx - 1.0) / 2.0],
                          [0.0, sy, (sy - 1.0) / 2.0],
                          [0.0, 0.0, 1.0]])
        return Calibration(P={k: scale @ p for k, p in self.P.items()}, Tr=self.Tr,
                           path=self.path, extra=dict(self.extra))


def read_calib(path: str | os.PathLike) -> Calibration:
    """Read a KITTI odometry ``calib.txt`` ("P0: 12 numbers", ..., "Tr: 12 numbers")."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"calibration file {path} does not exist; restore calib.txt of the "
                        "sequence (lines 'P0: 12 numbers' ...)")
    P: dict[str, np.ndarray] = {}
    Tr: np.ndarray | None = None
    extra: dict[str, np.ndarray] = {}
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            key, colon, rest = line.partition(":")
            key = key.strip()
            if not colon or not key:
                raise DataError(f"{path}:{lineno}: no 'KEY:' label; each calib.txt line reads "
                                "like 'P0: 12 numbers'")
            try:
                values = np.array([float(v) for v in rest.split()], dtype=np.float64)
            except ValueError:
                if key in ("P0", "P1", "P2", "P3", "Tr"):
                    raise DataError(f"{path}:{lineno}: {key} holds a value that is not a number; "
                                    "it must be 12 numbers") from None
                continue  # e.g. "calib_time: 09-Jan-2012 ...": not ours
            if not np.all(np.isfinite(values)):
                raise DataError(f"{path}:{lineno}: {key} holds NaN or infinity; fix the row")
            is_projection = key.startswith("P") and key[1:].isdigit()
            if is_projection or key == "Tr":
                if values.size != 12:
                    raise DataError(f"{path}:{lineno}: {key} has {values.size} numbers; it must "
                                    "have 12 (row-major 3x4)")
                if is_projection:
                    P[key] = values.reshape(3, 4)
                else:
                    Tr = np.eye(4)
                    Tr[:3, :4] = values.reshape(3, 4)
            else:
                extra[key] = values
    if not P:
        raise DataError(f"{path} holds no projection rows (P0: ... P3:); it is not a KITTI "
                        "odometry calib.txt")
    return Calibration(P=P, Tr=Tr, path=path, extra=extra)


def read_times(path: str | os.PathLike) -> np.ndarray:
    """Read ``times.txt``: one timestamp in seconds a line -> ``float64 (N,)``, non-decreasing."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"timestamp file {path} does not exist; restore times.txt (one time in "
                        "seconds a line)")
    values: list[float] = []
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 1:
                raise DataError(f"{path}:{lineno}: {len(fields)} values; times.txt holds one "
                                "time in seconds a line")
            try:
                value = float(fields[0])
            except ValueError:
                raise DataError(f"{path}:{lineno}: {fields[0][:40]!r} is not a number; "
                                "times.txt holds one time in seconds a line") from None
            if not np.isfinite(value):
                raise DataError(f"{path}:{lineno}: NaN or infinite time; fix the line")
            values.append(value)
    if not values:
        raise DataError(f"timestamp file {path} is empty; it must hold one time a frame")
    times = np.asarray(values, dtype=np.float64)
    back = np.flatnonzero(np.diff(times) < 0)
    if back.size:
        raise DataError(f"{path}: time goes backwards at frame {int(back[0]) + 1}; timestamps "
                        "must not decrease")
    return times


# --------------------------------------------------------------------------- data set


class KittiOdometry:
    """A KITTI-odometry-layout root: ``ROOT/sequences/NN/...`` and ``ROOT/poses/NN.txt``."""

    def __init__(self, root: str | os.PathLike) -> None:
        root = Path(root).expanduser()
        if not root.exists():
            raise DataError(f"KITTI root {root} does not exist; {_HINT_ROOT}")
        if not root.is_dir():
            raise DataError(f"KITTI root {root} is not a folder; {_HINT_ROOT}")
        if not (root / "sequences").is_dir():
            if root.name == "sequences":
                hint = f"give its parent {root.parent} instead"
            elif any(root.glob("image_*")):
                hint = f"that looks like one sequence folder; give {root.parent.parent} instead"
            else:
                hint = _HINT_ROOT
            raise DataError(f"KITTI root {root} has no sequences/ folder; {hint}")
        self.root = root

    def __repr__(self) -> str:
        return f"KittiOdometry({str(self.root)!r})"

    @property
    def sequences_dir(self) -> Path:
        return self.root / "sequences"

    def sequences(self) -> list[str]:
        """Ids (two-digit strings) of the sequence folders present, sorted."""
        ids = {normalise_sequence_id(e.name) for e in os.scandir(self.sequences_dir)
               if e.is_dir() and e.name.isdigit()}
        return sorted(ids, key=int)

    def sequence_dir(self, seq: int | str) -> Path:
        """The folder of sequence ``seq``; DataError naming the sequences present if missing."""
        seq = normalise_sequence_id(seq)
        exact = self.sequences_dir / seq
        if exact.is_dir():
            return exact
        for entry in os.scandir(self.sequences_dir):
            if entry.is_dir() and entry.name.isdigit() and int(entry.name) == int(seq):
                return Path(entry.path)
        present = ", ".join(self.sequences()) or "none"
        raise DataError(f"sequence {seq} not found: no folder {exact} (sequences present: "
                        f"{present}); pick one of those or add the sequence")

    def pose_path(self, seq: int | str) -> Path:
        return self.root / "poses" / f"{normalise_sequence_id(seq)}.txt"

    def has_poses(self, seq: int | str) -> bool:
        """Whether ``poses/NN.txt`` exists (KITTI ships poses for 00-10 only)."""
        return self.pose_path(seq).is_file()

    def sequence(self, seq: int | str, camera: int | str | None = None) -> KittiSequence:
        """Open sequence ``seq`` with ``camera`` (default image_2 if present, else image_0)."""
        return KittiSequence(self, seq, camera)


class KittiSequence:
    """One sequence of a :class:`KittiOdometry` root, seen through one camera.

    Frames are keyed by the number in their file name (``000042.png`` -> 42) and must run from
    0 without gaps, as in KITTI. ``image_size`` is (H, W) of frame 0; every loaded frame is
    checked against it.
    """

    def __init__(self, dataset: KittiOdometry | str | os.PathLike, seq: int | str,
                 camera: int | str | None = None) -> None:
        self.dataset = dataset if isinstance(dataset, KittiOdometry) else KittiOdometry(dataset)
        self.root = self.dataset.root
        self.seq = normalise_sequence_id(seq)
        self.seq_dir = self.dataset.sequence_dir(self.seq)
        present = self.cameras()
        if camera is None:
            chosen = next((c for c in CAMERA_PREFERENCE if c in present), present[0] if present
                          else None)
            if chosen is None:
                raise DataError(f"sequence {self.seq} has no camera folder (image_0 ... image_3) "
                                f"in {self.seq_dir}; add the frames as image_2/000000.png ...")
        else:
            chosen = _camera_name(camera)
            if chosen not in present:
                raise DataError(f"camera {chosen} not found in {self.seq_dir} (cameras present: "
                                f"{', '.join(present) or 'none'}); pick one of those")
        self.camera = chosen
        self.camera_dir = self.seq_dir / chosen
        self._files = _frames.index_frame_files(self.camera_dir)
        self._check_numbering()
        self._aux_index: dict[str, dict[int, Path]] = {}

    def _check_numbering(self) -> None:
        if not self._files:
            raise DataError(f"{self.camera_dir} holds no frame images (000000.png ...); add the "
                            f"frames or choose another camera ({', '.join(self.cameras())})")
        indices = list(self._files)
        if indices[0] != 0:
            raise DataError(f"frames in {self.camera_dir} start at {self._files[indices[0]].name}"
                            "; KITTI numbering starts at 000000: renumber the frames from 0")
        if indices[-1] != len(indices) - 1:
            missing = next(i for i, k in enumerate(indices) if i != k)
            suffix = self._files[0].suffix
            raise DataError(f"frame {missing:06d}{suffix} is missing from {self.camera_dir} "
                            f"(frames 0..{indices[-1]} expected without gaps); restore it or "
                            "renumber the frames")

    def __repr__(self) -> str:
        return (f"KittiSequence(root={str(self.root)!r}, seq={self.seq!r}, "
                f"camera={self.camera!r}, n_frames={self.n_frames})")

    def __len__(self) -> int:
        return self.n_frames

    # ---------------------------------------------------------------- frames and images

    def cameras(self) -> list[str]:
        """Camera folders (``image_k``) present in the sequence folder, sorted."""
        return sorted(e.name for e in os.scandir(self.seq_dir)
                      if e.is_dir() and e.name.startswith("image_"))

    @property
    def frame_indices(self) -> list[int]:
        return list(self._files)

    @property
    def n_frames(self) -> int:
        return len(self._files)

    def _check_index(self, i: int) -> int:
        if isinstance(i, bool) or int(i) != i or int(i) not in self._files:
            raise DataError(f"frame {i} not in sequence {self.seq} (0:{self.n_frames} on disk at "
                            f"{self.camera_dir}); choose a frame in that range")
        return int(i)

    def frame_path(self, i: int) -> Path:
        return self._files[self._check_index(i)]

    def frames(self, frame_range: str | None = None) -> range:
        """Validate ``"START:END"`` (END exclusive; see parse_frame_range) against the disk."""
        return _frames.parse_frame_range(frame_range, self.n_frames, f"sequence {self.seq}",
                                         where=str(self.camera_dir))

    @cached_property
    def _frame0(self) -> tuple[tuple[int, int], int]:
        """(H, W) and stored channel count of frame 0, which every frame must share."""
        rgb, channels = _frames.read_frame(self.frame_path(0))
        return (int(rgb.shape[0]), int(rgb.shape[1])), channels

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of frame 0; the size every frame of the sequence must have."""
        return self._frame0[0]

    @property
    def is_colour(self) -> bool:
        """Whether frame 0 (and so every frame) is a colour image; gray frames are replicated."""
        return _frames.is_colour(self._frame0[1])

    def load_rgb(self, i: int) -> np.ndarray:
        """Frame ``i`` as ``uint8 (H, W, 3)`` RGB (gray replicated); its size and whether it is
        gray or colour are checked against frame 0."""
        path = self.frame_path(i)
        rgb, channels = _frames.read_frame(path)
        if rgb.shape[:2] != self.image_size:
            h, w = rgb.shape[:2]
            h0, w0 = self.image_size
            raise DataError(f"{path} is {w}x{h} pixels but frame 0 of sequence {self.seq} is "
                            f"{w0}x{h0}; all frames of a sequence must have one size: resize or "
                            "replace this frame")
        if _frames.is_colour(channels) != self.is_colour:
            # a gray frame among colour ones (or the reverse) would reach the network as a
            # different kind of input without a word
            kind, kind0 = ("colour", "gray") if _frames.is_colour(channels) else ("gray", "colour")
            expected = _CAMERA_KIND.get(self.camera)
            camera = f"; {self.camera} is KITTI's {expected} camera" if expected else ""
            raise DataError(f"{path} is a {kind} image but frame 0 of sequence {self.seq} is "
                            f"{kind0}{camera}: all frames of a sequence must be gray or all "
                            f"colour: convert or replace this frame")
        return rgb

    def load_image(self, i: int, size: tuple[int, int] | None = None) -> np.ndarray:
        """Frame ``i`` as ``float32 (3, h, w)`` in [0, 1] (see frames.to_image)."""
        return _frames.to_image(self.load_rgb(i), size)

    def _check_pair(self, i: int) -> int:
        i = self._check_index(i)
        if i == 0:
            raise DataError(f"frame 0 of sequence {self.seq} has no previous frame; pairs "
                            f"(t-1, t) start at frame 1: use frames 1:{self.n_frames}")
        return i

    def load_pair(self, i: int, size: tuple[int, int] | None = None) -> np.ndarray:
        """Frames ``i-1`` and ``i`` stacked as ``float32 (6, h, w)`` in [0, 1], ``i >= 1``."""
        i = self._check_pair(i)
        return np.concatenate([self.load_image(i - 1, size), self.load_image(i, size)], axis=0)

    def load_window(self, frames: Iterable[int], size: tuple[int, int] | None = None) -> np.ndarray:
        """Pairs ``(t-1, t)`` for each ``t`` in ``frames`` as ``float32 (T, 6, h, w)`` in [0, 1]; each
        image is read once even where consecutive pairs share it."""
        wanted = [self._check_pair(t) for t in frames]
        if not wanted:
            raise ValueError("load_window needs at least one frame")
        inputs: dict[int, np.ndarray] = {}
        for t in wanted:
            for k in (t - 1, t):
                if k not in inputs:
                    inputs[k] = self.load_image(k, size)
        return np.stack([np.concatenate([inputs[t - 1], inputs[t]], axis=0) for t in wanted])

    # ---------------------------------------------------------------- calibration and times

    @property
    def calib_path(self) -> Path:
        return self.seq_dir / "calib.txt"

    @cached_property
    def calib(self) -> Calibration | None:
        """The sequence's calibration, or ``None`` when there is no calib.txt."""
        return read_calib(self.calib_path) if self.calib_path.is_file() else None

    def calib_for_size(self, size: tuple[int, int]) -> Calibration | None:
        """The calibration of frames resized to ``size = (h, w)``."""
        if self.calib is None:
            return None
        h, w = size
        h0, w0 = self.image_size
        return self.calib.scaled(w / w0, h / h0)

    @property
    def times_path(self) -> Path:
        return self.seq_dir / "times.txt"

    @cached_property
    def times(self) -> np.ndarray | None:
        """Timestamps in seconds (one a frame), or ``None`` when there is no times.txt."""
        if not self.times_path.is_file():
            return None
        times = read_times(self.times_path)
        if len(times) != self.n_frames:
            raise DataError(f"{self.times_path} holds {len(times)} times but {self.camera_dir} "
                            f"has {self.n_frames} frames; give one time a frame")
        return times

    # ---------------------------------------------------------------- ground truth

    @property
    def pose_path(self) -> Path:
        return self.dataset.pose_path(self.seq)

    @property
    def has_ground_truth(self) -> bool:
        """Whether ``poses/NN.txt`` exists (its content is checked when ``poses`` is read)."""
        return self.pose_path.is_file()

    @property
    def ground_truth_note(self) -> str:
        """One line saying whether the sequence has ground truth, for logs and reports."""
        if self.has_ground_truth:
            return f"sequence {self.seq} has ground truth ({self.pose_path})"
        return (f"sequence {self.seq} has no ground truth (no poses/{self.seq}.txt under "
                f"{self.root}): metrics and loss need poses")

    @cached_property
    def poses(self) -> np.ndarray | None:
        """Camera-to-world poses ``float64 (N, 4, 4)`` in frame order, or ``None`` without a pose
        file. The 13-number (indexed) form is keyed by frame index and must cover every frame on
        disk; the 12-number form must have exactly one line a frame."""
        if not self.has_ground_truth:
            return None
        pose_file = read_pose_file(self.pose_path)
        if pose_file.indexed:
            table = pose_file.as_dict()
            missing = [i for i in self._files if i not in table]
            if missing:
                shown = ", ".join(str(i) for i in missing[:5]) + (" ..." if len(missing) > 5
                                                                  else "")
                raise DataError(f"{self.pose_path} has no pose for {len(missing)} frame(s) of "
                                f"{self.camera_dir} (frames {shown}); add an 'index + 12 "
                                "numbers' line for each frame on disk")
            return np.stack([table[i] for i in self._files])
        if len(pose_file) != self.n_frames:
            raise DataError(f"{self.pose_path} holds {len(pose_file)} poses but "
                            f"{self.camera_dir} has {self.n_frames} frames; give one pose line a "
                            "frame (or kitti-odom-eval's 'frame index + 12 numbers' form)")
        return pose_file.poses

    def _require_poses(self) -> np.ndarray:
        poses = self.poses
        if poses is None:
            raise DataError(f"{self.ground_truth_note}; add {self.pose_path} or choose a "
                            "sequence with poses")
        return poses

    def relative_pose(self, i: int) -> np.ndarray:
        """Target increment of frame ``i >= 1``: ``inv(P_{i-1}) P_i`` as (4, 4) float64."""
        i = self._check_pair(i)
        poses = self._require_poses()
        return np.linalg.solve(poses[i - 1], poses[i])

    def relative_poses(self) -> np.ndarray:
        """``inv(P_{t-1}) P_t`` for t = 1 .. N-1 as ``(N-1, 4, 4)`` float64."""
        poses = self._require_poses()
        return np.linalg.solve(poses[:-1], poses[1:])

    # ---------------------------------------------------------------- auxiliary folders

    def aux_folders(self) -> dict[str, Path]:
        """Folders of numbered images beside the cameras (e.g. ``semantic``, ``dynamic``),
        by name."""
        found: dict[str, Path] = {}
        for entry in sorted(os.scandir(self.seq_dir), key=lambda e: e.name):
            if not entry.is_dir() or entry.name.startswith("image_"):
                continue
            if entry.name not in self._aux_index:
                index = _frames.index_frame_files(Path(entry.path))
                if not index:
                    continue
                self._aux_index[entry.name] = index
            found[entry.name] = Path(entry.path)
        return found

    def aux_path(self, kind: str, i: int) -> Path:
        """The file of frame ``i`` in auxiliary folder ``kind``."""
        folders = self.aux_folders()
        if kind not in folders:
            raise DataError(f"sequence {self.seq} has no auxiliary folder {kind!r} in "
                            f"{self.seq_dir} (present: {', '.join(folders) or 'none'}); "
                            "generate or add it, or use one of those")
        i = self._check_index(i)
        path = self._aux_index[kind].get(i)
        if path is None or not path.is_file():
            missing = path if path is not None else folders[kind] / f"{i:06d}.png"
            raise DataError(f"{missing} is missing (frame {i} of "
                            f"sequence {self.seq}); add one {kind} image a frame")
        return path

    def load_aux(self, kind: str, i: int) -> np.ndarray:
        """Frame ``i`` of auxiliary folder ``kind`` as stored (label ids ``(H, W)``, or RGB),
        checked to have the frames' size."""
        path = self.aux_path(kind, i)
        image = _frames.load_label_image(path)
        if image.shape[:2] != self.image_size:
            h, w = image.shape[:2]
            h0, w0 = self.image_size
            raise DataError(f"{path} is {w}x{h} pixels but the frames of sequence {self.seq} are "
                            f"{w0}x{h0}; {kind} images must match the frames")
        return image
