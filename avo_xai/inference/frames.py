"""Frames of a sequence held once at a model's input size, shared by every model that runs."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np
import torch

from avo_xai._progress import tqdm
from avo_xai.data.frames import resize_rgb
from avo_xai.data.kitti import KittiSequence


@dataclass
class FrameStack:
    """uint8 frames (N, 3, H, W) of ``frames`` (indices into the sequence) at one input size."""

    sequence: KittiSequence
    frames: range
    size: tuple[int, int]
    data: np.ndarray
    # the running hash (hex) of the sequence's frames before the stack's first frame, for a stack
    # that starts later (a shard's window); None: the stack starts the hash chain itself
    hash_seed: str | None = None
    # running content hashes (see running_hash), computed on first use; ``data`` is not changed
    # in place after loading (mirrored() makes a new stack), so they stay valid
    _hashes: list[str] | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def load(cls, sequence: KittiSequence, frames: range, size: tuple[int, int],
             progress: bool = True, hash_seed: str | None = None) -> FrameStack:
        h, w = size
        data = np.empty((len(frames), 3, h, w), np.uint8)
        for k, i in enumerate(tqdm(frames, desc=f"read {sequence.seq}", unit="frame",
                                   disable=not progress, leave=False)):
            data[k] = resize_rgb(sequence.load_rgb(i), (h, w)).transpose(2, 0, 1)
        return cls(sequence=sequence, frames=frames, size=(h, w), data=data, hash_seed=hash_seed)

    def running_hash(self, frame: int) -> str:
        """sha256 (hex) of the frames from the stack's first frame through sequence frame ``frame``
        as the network sees them: h_k = sha256(h_{k-1} || shape, dtype || bytes of frame k).

        The attribution of frame t depends on the pair (t-1, t) and, through the LSTM state, on
        every earlier frame of the stack, so h_t identifies all of its image input; the sequence
        path does not enter (a copy of the same frames elsewhere has the same hashes). A stack
        with a ``hash_seed`` continues the chain of the frames before it, so a window of a
        sequence has the hashes of the whole stack."""
        if self._hashes is None:
            h = (bytes.fromhex(self.hash_seed) if self.hash_seed is not None else
                 hashlib.sha256(f"avo-xai FrameStack v1 first={self.frames.start} "
                                f"step={self.frames.step}".encode()).digest())
            hashes = []
            for k in range(len(self.data)):
                img = np.ascontiguousarray(self.data[k])
                m = hashlib.sha256(h)
                m.update(f"{img.shape}{img.dtype.str}".encode())
                m.update(img.data)
                h = m.digest()
                hashes.append(h.hex())
            self._hashes = hashes
        k = self.frames.index(frame)  # ValueError for a frame the stack does not hold
        return self._hashes[k]

    def mirrored(self) -> FrameStack:
        """The frames mirrored left-right: the drive through the mirror-image world (see
        :func:`avo_xai.geometry.mirror_poses`)."""
        return FrameStack(sequence=self.sequence, frames=self.frames, size=self.size,
                          data=np.ascontiguousarray(self.data[..., ::-1]), hash_seed=self.hash_seed)

    def images(self, start: int, stop: int) -> torch.Tensor:
        """Local frames start..stop-1 as float RGB in [0, 1], (stop-start, 3, H, W)."""
        return torch.from_numpy(self.data[start:stop]).float().div_(255.0)

    def model_pairs(self, model, start: int, stop: int) -> torch.Tensor:
        """Network input (stop-start, 6, H, W) of ``model`` for pairs ending at local frames
        start..stop-1 (local frame k >= 1 pairs with k-1): the images through its ``preprocess``."""
        f = model.preprocess(self.images(start - 1, stop))
        return torch.cat([f[:-1], f[1:]], dim=1)
