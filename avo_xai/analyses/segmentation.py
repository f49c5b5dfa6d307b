"""Per-frame segmentation for the analyses: the built-in semantic masks or a user folder, with
moving objects from the built-in ground truth or, lacking it, the vehicle and person classes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from avo_xai.data.labels import LabelSet
from avo_xai.data.masks import MaskFolder
from avo_xai.errors import DataError

#: Cityscapes categories whose classes can move (car, truck, bus, ..., person, rider)
MOVABLE_CATEGORIES = ("vehicle", "human")


class SegmentationSource:
    """Label masks per frame, resized with nearest neighbour to the size asked for."""

    def __init__(self, masks: MaskFolder, origin: str, frame_size: tuple[int, int],
                 dynamic_folder: Path | None = None) -> None:
        self.masks = masks
        self.origin = origin
        self.frame_size = tuple(frame_size)
        self.dynamic_folder = dynamic_folder
        self.notes: list[str] = []
        self._cache: dict[tuple[int, tuple[int, int]], np.ndarray] = {}

    @classmethod
    def for_sequence(cls, sequence, seg_masks: str | Path | None = None, class_map: str | Path | None = None,
                     encoding: str = "auto") -> SegmentationSource:
        """The user's masks when given, else the sequence's own (built-in data)."""
        aux = sequence.aux_folders()
        if seg_masks is None:
            if "semantic" not in aux:
                raise DataError(f"sequence {sequence.seq} at {sequence.seq_dir} has no semantic masks; give "
                                "--seg-masks DIR (one label PNG per frame)")
            return cls(MaskFolder(aux["semantic"], LabelSet.cityscapes_ids(), "ids"),
                       "built-in semantic masks (Cityscapes label ids)", sequence.image_size, aux.get("dynamic"))
        labels = LabelSet.from_class_map(class_map) if class_map else None
        return cls(MaskFolder(seg_masks, labels, encoding), f"masks in {seg_masks}", sequence.image_size)

    @property
    def label_set(self) -> LabelSet:
        return self.masks.label_set

    def require(self, frames) -> None:
        self.masks.require(frames)

    def labels(self, frame: int, size: tuple[int, int]) -> np.ndarray:
        key = (frame, tuple(size))
        if key not in self._cache:
            mask = self.masks.load(frame, size)
            if mask.source_size != self.frame_size and not any("resized" in n for n in self.notes):
                self.notes.append(f"masks are {mask.source_size[0]}x{mask.source_size[1]} but the frames "
                                  f"{self.frame_size[0]}x{self.frame_size[1]}: resized with nearest neighbour")
            self._cache[key] = mask.values
        return self._cache[key]

    def moving(self, frame: int, size: tuple[int, int]) -> np.ndarray:
        """Bool mask of moving (built-in ground truth) or movable (vehicle/person) pixels."""
        if self.dynamic_folder is None:
            return np.isin(self.labels(frame, size), self.movable_values())
        path = self.dynamic_folder / f"{frame:06d}.png"
        m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if m is None:
            raise DataError(f"moving-object mask {path} is missing or unreadable; regenerate the built-in "
                            "data (delete its cache folder)")
        h, w = size
        return cv2.resize((m > 0).astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST_EXACT) > 0

    @property
    def moving_origin(self) -> str:
        if self.dynamic_folder is not None:
            return "ground-truth moving-object masks"
        names = [c.name for c in self.label_set.classes if c.value in self.movable_values()]
        return "potentially moving classes (" + ", ".join(names) + ") of the segmentation masks"

    def movable_values(self) -> list[int]:
        vals = [c.value for c in self.label_set.classes if c.category in MOVABLE_CATEGORIES]
        return vals or [c.value for c in self.label_set.classes if c.name in ("car", "person")]
