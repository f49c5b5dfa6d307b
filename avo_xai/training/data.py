"""Training data: frames held in memory at the model's input size, targets from ground truth,
and random sub-sequences of random lengths with a held-out validation share."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from avo_xai._progress import tqdm
from avo_xai.data.frames import resize_rgb
from avo_xai.data.kitti import KittiOdometry
from avo_xai.errors import DataError
from avo_xai.geometry import mirror_poses, relative_poses, se3_log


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


@dataclass(frozen=True)
class Window:
    seq: int  # index into the list of sequences
    start: int  # first pair (pair k joins frames k and k+1)
    length: int  # steps of the window
    stride: int = 1  # frames per step: 2 skips every other frame (the motion of a faster drive)

    @property
    def span(self) -> int:
        """Consecutive pairs the window covers."""
        return self.length * self.stride


class WindowSampler:
    """Random sub-sequences of random lengths (the paper's sampling), redrawn every epoch.

    Pairs are grouped in blocks; a seeded ``val_fraction`` of the blocks is held out for
    validation, and training windows never reach into them.
    """

    def __init__(self, pair_counts: list[int], min_len: int, max_len: int, batch_size: int,
                 val_fraction: float = 0.05, block: int = 25, seed: int = 0, skip: float = 0.0) -> None:
        if not 1 <= min_len <= max_len:
            raise ValueError("need 1 <= min_len <= max_len")
        self.skip = skip  # share of training batches whose windows take every other frame
        self.min_len, self.max_len, self.batch_size = min_len, max_len, batch_size
        rng = np.random.default_rng(seed)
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
        top = self.max_len if max_len is None else max(self.min_len, min(max_len, self.max_len))
        batches, covered = [], 0
        while covered < self.n_train_pairs:
            length = int(rng.integers(self.min_len, top + 1))
            stride = 2 if self.skip and rng.random() < self.skip else 1
            starts = self._starts[length * stride]
            weights = np.array([len(p) for p in starts], float)
            seqs = rng.choice(len(starts), size=self.batch_size, p=weights / weights.sum())
            batch = [Window(int(s), int(rng.choice(starts[s])), length, stride) for s in seqs]
            batches.append(batch)
            covered += length * self.batch_size
        return batches

    def val_batches(self) -> list[list[Window]]:
        """Fixed tiling of the held-out blocks into windows of max_len (the last may be shorter)."""
        windows = []
        for s, a, b in self.val_blocks:
            for k in range(a, b, self.max_len):
                windows.append(Window(s, k, min(self.max_len, b - k)))
        by_len: dict[int, list[Window]] = {}
        for w in windows:
            by_len.setdefault(w.length, []).append(w)
        return [ws[i:i + self.batch_size] for _, ws in sorted(by_len.items())
                for i in range(0, len(ws), self.batch_size)]


def make_batch(data: list[SequenceData], windows: list[Window], flip: np.ndarray | None = None):
    """Stack windows into pairs (B, T, 6, H, W) float32 in [-0.5, 0.5] and T* (B, T, 4, 4)."""
    pairs, targets = [], []
    for k, w in enumerate(windows):
        d = data[w.seq]
        f = d.frames[w.start:w.start + w.span + 1:w.stride].float().div_(255.0).sub_(0.5)
        p = torch.cat([f[:-1], f[1:]], dim=1)
        T = d.T_star[w.start:w.start + w.span]
        if w.stride > 1:  # inv(P_k) P_{k+s} = T*_k ... T*_{k+s-1}
            T = T.reshape(w.length, w.stride, 4, 4)
            T = torch.stack([torch.linalg.multi_dot(list(step)) for step in T])
        if flip is not None and flip[k]:
            p = p.flip(-1)
            T = mirror_poses(T)  # both frames mirrored about the vertical image axis
        pairs.append(p)
        targets.append(T)
    return torch.stack(pairs), torch.stack(targets)
