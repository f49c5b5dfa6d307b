"""Training data: frames held in memory at the model's input size, targets from ground truth,
and random sub-sequences of random lengths with a held-out validation share."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from avo_xai._progress import tqdm
from avo_xai.data.frames import resize_rgb
from avo_xai.data.kitti import KittiOdometry
from avo_xai.errors import DataError
from avo_xai.geometry import mirror_poses, relative_poses, se3_log
from avo_xai.models.protocol import default_preprocess


@dataclass
class SequenceData:
    """One sequence: uint8 frames (N, 3, H, W) at input size, T* (N-1, 4, 4) and xi* (N-1, 6)."""

    seq: str
    frames: torch.Tensor
    T_star: torch.Tensor
    xi_star: np.ndarray

    @property
    def n_pairs(self) -> int:
        return len(self.T_star)


def load_sequence_data(root: Path, seq: str, size: tuple[int, int], camera: str | None = None,
                       progress: bool = True) -> SequenceData:
    s = KittiOdometry(root).sequence(seq, camera=camera)
    if not s.has_ground_truth:
        raise DataError(f"{s.ground_truth_note}; training needs poses (drop {seq} from --train-seqs)")
    h, w = size
    frames = np.empty((s.n_frames, 3, h, w), np.uint8)
    for i in tqdm(range(s.n_frames), desc=f"load {seq}", unit="frame", disable=not progress, leave=False):
        frames[i] = resize_rgb(s.load_rgb(i), (h, w)).transpose(2, 0, 1)
    rel = relative_poses(s.poses)
    return SequenceData(seq=seq, frames=torch.from_numpy(frames), T_star=torch.as_tensor(rel, dtype=torch.float32),
                        xi_star=se3_log(rel))


#: what a step of a training window may be replaced by (see :class:`PairEdits`)
EDIT_NONE, EDIT_STATIC, EDIT_REVERSED, EDIT_BLACK = "", "static", "reversed", "black"


@dataclass(frozen=True)
class PairEdits:
    """Per-step probabilities of the edits that make a network read motion from its pair.

    A network trained on real windows only can estimate the speed from its memory: the shipped
    pair of an earlier version drove forward at 85-90 % of the speed on a reversed pair. Edited
    steps give the memory a motion it cannot predict, with the target that the pair shows:
    ``static`` (frame t twice: no motion), ``reversed`` ((t, t-1): the inverse motion),
    ``black`` (both frames black: no motion seen, so none estimated), and ``drop`` (the step
    skips a frame: twice the motion, at a random step of the window). ``static_views`` is the
    share of static steps whose frame is first seen through a random :class:`StaticView`: the
    target stays exactly zero whatever the view, so the network learns that two identical frames
    mean no motion for scenes and framings the training worlds do not show (an earlier DeepVO
    gave 0.13 m a frame for a static real KITTI pair and 0.01 m for a built-in one).
    """

    static: float = 0.0
    reversed: float = 0.0
    black: float = 0.0
    drop: float = 0.0
    static_views: float = 0.0

    def __post_init__(self) -> None:
        for name in ("static", "reversed", "black", "drop", "static_views"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"pair edit probability {name}={v} is not in [0, 1]")
        if self.static + self.reversed + self.black > 1.0:
            raise ValueError("the static, reversed and black probabilities sum to more than 1")

    @property
    def any(self) -> bool:
        return bool(self.static or self.reversed or self.black or self.drop)

    def draw(self, rng: np.random.Generator, length: int) -> tuple[tuple[int, ...] | None, tuple[str, ...] | None]:
        """Frame offsets (length + 1, from 0) and the edit of each step, or None where unchanged."""
        offsets = None
        if self.drop:
            offsets = tuple(int(v) for v in np.concatenate([[0], np.cumsum(1 + (rng.random(length) < self.drop))]))
        edits = None
        p_edit = self.static + self.reversed + self.black
        if p_edit:
            u = rng.random(length)
            kinds = np.full(length, EDIT_NONE, dtype=object)
            kinds[u < self.static + self.reversed + self.black] = EDIT_BLACK
            kinds[u < self.static + self.reversed] = EDIT_REVERSED
            kinds[u < self.static] = EDIT_STATIC
            if (kinds != EDIT_NONE).any():
                edits = tuple(str(k) for k in kinds)
        return offsets, edits

    def draw_views(self, rng: np.random.Generator, edits: tuple[str, ...] | None) -> tuple[int, ...] | None:
        """A :class:`StaticView` seed for each static step that gets one (-1 elsewhere), or None."""
        if not self.static_views or edits is None:
            return None
        seeds = tuple(int(rng.integers(2**31)) if k == EDIT_STATIC and rng.random() < self.static_views else -1
                      for k in edits)
        return seeds if any(v >= 0 for v in seeds) else None


@dataclass(frozen=True)
class Window:
    seq: int  # index into the list of sequences
    start: int  # first pair (pair k joins frames k and k+1)
    length: int  # steps of the window
    stride: int = 1  # frames per step: 2 skips every other frame (the motion of a faster drive)
    offsets: tuple[int, ...] | None = None  # frame of each step's end from ``start`` (length + 1)
    edits: tuple[str, ...] | None = None  # per step: "" or a PairEdits kind
    views: tuple[int, ...] | None = None  # per step: a StaticView seed for a static step, or -1

    @property
    def span(self) -> int:
        """Consecutive pairs the window covers."""
        return self.offsets[-1] if self.offsets is not None else self.length * self.stride

    def frame_offsets(self) -> list[int]:
        """The window's frames, from ``start`` (length + 1 of them)."""
        if self.offsets is not None:
            return list(self.offsets)
        return [k * self.stride for k in range(self.length + 1)]


class WindowSampler:
    """Random sub-sequences of random lengths (the paper's sampling), redrawn every epoch.

    Pairs are grouped in blocks; a seeded ``val_fraction`` of the blocks is held out for
    validation, and training windows never reach into them.
    """

    def __init__(self, pair_counts: list[int], min_len: int, max_len: int, batch_size: int,
                 val_fraction: float = 0.05, block: int = 25, seed: int = 0, skip: float = 0.0,
                 edits: PairEdits | None = None) -> None:
        if not 1 <= min_len <= max_len:
            raise ValueError("need 1 <= min_len <= max_len")
        self.skip = skip  # share of training batches whose windows take every other frame
        self.edits = edits or PairEdits()
        self.min_len, self.max_len, self.batch_size = min_len, max_len, batch_size
        rng = np.random.default_rng(seed)
        self._val_seed = seed + 104729
        blocks = [(s, a, min(a + block, n)) for s, n in enumerate(pair_counts) for a in range(0, n, block)]
        n_val = max(1, int(round(val_fraction * len(blocks)))) if val_fraction > 0 else 0
        val_ids = set(rng.choice(len(blocks), size=n_val, replace=False).tolist()) if n_val else set()
        self.val_blocks = [blocks[i] for i in sorted(val_ids)]
        self.train_mask = [np.ones(n, bool) for n in pair_counts]
        for s, a, b in self.val_blocks:
            self.train_mask[s][a:b] = False
        self.n_train_pairs = int(sum(m.sum() for m in self.train_mask))
        self.n_val_pairs = int(sum(b - a for _, a, b in self.val_blocks))
        # starts[S][s]: pair indices where S consecutive pairs fit inside training pairs
        self._starts = {}
        spans = set(range(min_len, max_len + 1)) | ({2 * k for k in range(min_len, max_len + 1)} if skip else set())
        if self.edits.drop:  # a dropped frame per step at most: any span from length to twice it
            spans |= set(range(min_len, 2 * max_len * (2 if skip else 1) + 1))
        for span in sorted(spans):
            per = []
            for m in self.train_mask:
                ok = np.convolve(m.astype(int), np.ones(span, int), mode="valid") == span
                per.append(np.flatnonzero(ok))
            self._starts[span] = per
        if not any(len(p) for p in self._starts[max(spans)]):
            raise DataError(f"no training window of {max(spans)} frames fits the data; use shorter windows "
                            "or more frames")

    def train_batches(self, epoch_seed: int, max_len: int | None = None) -> list[list[Window]]:
        """About one pass over the training pairs: batches of same-length windows (lengths drawn
        from min_len..max_len, or a smaller ``max_len`` for this epoch)."""
        rng = np.random.default_rng(epoch_seed)
        # the views draw from their own stream, so that the windows stay those of a run without them
        view_rng = np.random.default_rng([epoch_seed, 7919])
        top = self.max_len if max_len is None else max(self.min_len, min(max_len, self.max_len))
        batches, covered = [], 0
        while covered < self.n_train_pairs:
            length = int(rng.integers(self.min_len, top + 1))
            stride = 2 if self.skip and rng.random() < self.skip else 1
            if not self.edits.any:
                starts = self._starts[length * stride]
                weights = np.array([len(p) for p in starts], float)
                seqs = rng.choice(len(starts), size=self.batch_size, p=weights / weights.sum())
                batch = [Window(int(s), int(rng.choice(starts[s])), length, stride) for s in seqs]
            else:
                batch = [self._edited_window(rng, length, stride, view_rng) for _ in range(self.batch_size)]
            batches.append(batch)
            covered += length * self.batch_size
        return batches

    def _edited_window(self, rng: np.random.Generator, length: int, stride: int,
                       view_rng: np.random.Generator) -> Window:
        offsets, edits = self.edits.draw(rng, length)
        if offsets is not None and stride > 1:  # a skipping batch keeps its stride on every step
            offsets = tuple(int(v) * stride for v in offsets)
        span = offsets[-1] if offsets is not None else length * stride
        starts = self._starts[span]
        weights = np.array([len(p) for p in starts], float)
        s = int(rng.choice(len(starts), p=weights / weights.sum()))
        return Window(s, int(rng.choice(starts[s])), length, stride, offsets, edits,
                      self.edits.draw_views(view_rng, edits))

    def val_batches(self) -> list[list[Window]]:
        """Fixed tiling of the held-out blocks into windows of max_len (the last may be shorter)."""
        windows = []
        # edited steps (never dropped frames: the tiling is fixed) drawn once with a fixed seed, so
        # that the validation loss also measures whether the network reads motion from the pair
        pair_only = PairEdits(static=self.edits.static, reversed=self.edits.reversed, black=self.edits.black)
        rng = np.random.default_rng(self._val_seed)
        for s, a, b in self.val_blocks:
            for k in range(a, b, self.max_len):
                length = min(self.max_len, b - k)
                edits = pair_only.draw(rng, length)[1] if pair_only.any else None
                windows.append(Window(s, k, length, edits=edits))
        by_len: dict[int, list[Window]] = {}
        for w in windows:
            by_len.setdefault(w.length, []).append(w)
        return [ws[i:i + self.batch_size] for _, ws in sorted(by_len.items())
                for i in range(0, len(ws), self.batch_size)]


def _motion(T_star: torch.Tensor, a: int, b: int) -> torch.Tensor:
    """inv(P_a) P_b for frames a < b: T*_a ... T*_{b-1}."""
    return T_star[a] if b == a + 1 else torch.linalg.multi_dot(list(T_star[a:b]))


#: ITU-R BT.601 luma weights: a colour frame as a gray camera (KITTI's image_0) sees it
_LUMA = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)


@dataclass(frozen=True)
class Photometric:
    """A window's camera response: gamma, contrast and brightness on both frames alike, and
    sensor noise of std ``noise`` drawn for each frame (real cameras differ from the renderer
    in all four; the motion the pair shows does not change)."""

    gamma: float = 1.0
    contrast: float = 1.0
    brightness: float = 0.0
    noise: float = 0.0
    seed: int = 0

    @classmethod
    def draw(cls, rng: np.random.Generator) -> Photometric:
        return cls(gamma=float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))), contrast=float(rng.uniform(0.6, 1.4)),
                   brightness=float(rng.uniform(-0.15, 0.15)), noise=float(rng.uniform(0.0, 0.03)),
                   seed=int(rng.integers(2**31)))

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) images in [0, 1] -> the same scene through this camera, in [0, 1]."""
        x = images.clamp(0.0, 1.0) ** self.gamma
        x = (x - 0.5) * self.contrast + 0.5 + self.brightness
        if self.noise:
            g = torch.Generator().manual_seed(self.seed)
            x = x + self.noise * torch.randn(x.shape, generator=g)
        return x.clamp(0.0, 1.0)


@dataclass(frozen=True)
class StaticView:
    """A random framing and optics of one image: an affine warp (shift, zoom, roll), an upside-down
    view, blur and an identical texture over both frames of a static pair. A real camera sees
    scenes laid out unlike the training worlds; for a static pair any view is exact (no motion)."""

    seed: int

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        """(3, H, W) in [0, 1] -> the same image seen another way, in [0, 1]."""
        rng = np.random.default_rng(self.seed)
        _, h, w = image.shape
        zoom = float(np.exp(rng.uniform(np.log(0.8), np.log(1.4))))
        angle = float(np.deg2rad(rng.uniform(-6.0, 6.0)))
        c, s = np.cos(angle) / zoom, np.sin(angle) / zoom
        theta = torch.tensor([[c, -s * h / w, rng.uniform(-0.3, 0.3)],
                              [s * w / h, c, rng.uniform(-0.3, 0.3)]], dtype=torch.float32)
        if rng.random() < 0.15:
            theta[1] = -theta[1]
        grid = torch.nn.functional.affine_grid(theta[None], [1, 3, h, w], align_corners=False)
        x = torch.nn.functional.grid_sample(image[None], grid, padding_mode="reflection", align_corners=False)
        if rng.random() < 0.4:  # a defocused view
            sigma = float(rng.uniform(0.5, 1.5))
            size = 2 * int(np.ceil(2 * sigma)) + 1
            blurred = cv2.GaussianBlur(x[0].permute(1, 2, 0).numpy(), (size, size), sigma,
                                       borderType=cv2.BORDER_REPLICATE)
            x = torch.from_numpy(blurred).permute(2, 0, 1)[None]
        if rng.random() < 0.5:  # fine texture the renderer does not draw (foliage, gravel), on both frames
            g = torch.Generator().manual_seed(int(rng.integers(2**31)))
            x = x + float(rng.uniform(0.03, 0.15)) * (torch.rand((1, 1, h, w), generator=g) - 0.5)
        return x[0].clamp(0.0, 1.0)


def make_batch(data: list[SequenceData], windows: list[Window], flip: np.ndarray | None = None,
               gray: np.ndarray | None = None, photometric: list[Photometric | None] | None = None):
    """Stack windows into network input pairs (B, T, 6, H, W) (the FlowNet convention of avo-xai's
    networks) and T* (B, T, 4, 4)."""
    pairs, targets = [], []
    eye = torch.eye(4)
    for k, w in enumerate(windows):
        d = data[w.seq]
        idx = [w.start + o for o in w.frame_offsets()]
        images = d.frames[idx].float().div_(255.0)
        if gray is not None and gray[k]:  # the window as a gray camera records it, replicated to RGB
            images = (images * _LUMA).sum(1, keepdim=True).expand_as(images)
        if photometric is not None and photometric[k] is not None:
            images = photometric[k](images)
        f = default_preprocess(images)
        p = torch.cat([f[:-1], f[1:]], dim=1)
        views = w.views or (-1,) * w.length
        T = torch.stack([_motion(d.T_star, a, b) for a, b in zip(idx[:-1], idx[1:])])
        for j, kind in enumerate(w.edits or ()):
            if kind == EDIT_STATIC:  # frame t twice: no motion
                same = f[j + 1] if views[j] < 0 else default_preprocess(StaticView(views[j])(images[j + 1]))
                p[j] = torch.cat([same, same])
                T[j] = eye
            elif kind == EDIT_REVERSED:  # (t, t-1): the inverse motion
                p[j] = torch.cat([f[j + 1], f[j]])
                T[j] = torch.linalg.inv(T[j])
            elif kind == EDIT_BLACK:  # nothing seen, nothing estimated
                p[j] = default_preprocess(torch.zeros_like(p[j]))
                T[j] = eye
        if flip is not None and flip[k]:
            p = p.flip(-1)
            T = mirror_poses(T)  # both frames mirrored about the vertical image axis
        pairs.append(p)
        targets.append(T)
    return torch.stack(pairs), torch.stack(targets)
