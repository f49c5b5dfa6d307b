"""Frames of a sequence held once at a model's input size, shared by every model that runs."""

from __future__ import annotations

from dataclasses import dataclass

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

    @classmethod
    def load(cls, sequence: KittiSequence, frames: range, size: tuple[int, int],
             progress: bool = True) -> FrameStack:
        h, w = size
        data = np.empty((len(frames), 3, h, w), np.uint8)
        for k, i in enumerate(tqdm(frames, desc=f"read {sequence.seq}", unit="frame",
                                   disable=not progress, leave=False)):
            data[k] = resize_rgb(sequence.load_rgb(i), (h, w)).transpose(2, 0, 1)
        return cls(sequence=sequence, frames=frames, size=(h, w), data=data)

    def mirrored(self) -> FrameStack:
        """The frames mirrored left-right: the drive through the mirror-image world (see
        :func:`avo_xai.geometry.mirror_poses`)."""
        return FrameStack(sequence=self.sequence, frames=self.frames, size=self.size,
                          data=np.ascontiguousarray(self.data[..., ::-1]))

    def pairs(self, start: int, stop: int) -> torch.Tensor:
        """Network input (stop-start, 6, H, W) for pairs ending at local frames start..stop-1
        (local frame k >= 1 pairs with k-1)."""
        f = torch.from_numpy(self.data[start - 1:stop]).float().div_(255.0).sub_(0.5)
        return torch.cat([f[:-1], f[1:]], dim=1)

    def pair(self, k: int) -> torch.Tensor:
        return self.pairs(k, k + 1)[0]
