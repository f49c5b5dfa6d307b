"""Per-frame segmentation for the analyses: the built-in semantic masks or a user folder, with
moving objects from the built-in ground truth or, lacking it, the vehicle and person classes."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from avo_xai.data.labels import LabelSet
from avo_xai.data.frames import load_label_image
from avo_xai.data.masks import MaskFolder, same_aspect
from avo_xai.errors import DataError

#: Cityscapes categories whose classes can move (car, truck, bus, ..., person, rider)
MOVABLE_CATEGORIES = ("vehicle", "human")
#: decoded masks kept at a time
MASK_CACHE = 16


class SegmentationSource:
    """Label masks per frame, resized with nearest neighbour to the size asked for.

    Masks must have the frames' aspect ratio (any size: they are scaled to the attribution
    size, as the frames are); masks of another aspect ratio would be stretched, and are refused
    unless ``resize_masks`` is set."""

    def __init__(self, masks: MaskFolder, origin: str, frame_size: tuple[int, int],
                 dynamic_folder: Path | None = None, resize_masks: bool = False) -> None:
        self.masks = masks
        self.origin = origin
        self.frame_size = tuple(frame_size)
        self.dynamic_folder = dynamic_folder
        self.resize_masks = resize_masks
        self.notes: list[str] = []
        # decoded masks of the last few frames (each is read for two pairs); bounded, so a long
        # run does not keep every frame's mask
        self._cache: OrderedDict[tuple[int, tuple[int, int]], np.ndarray] = OrderedDict()

    @classmethod
    def for_sequence(cls, sequence, seg_masks: str | Path | None = None, class_map: str | Path | None = None,
                     encoding: str = "auto", resize_masks: bool = False) -> SegmentationSource:
        """The user's masks when given, else the sequence's own (built-in data).

        ``resize_masks``: accept masks of another aspect ratio than the frames and stretch them
        (nearest neighbour); without it they raise :class:`DataError`."""
        aux = sequence.aux_folders()
        if seg_masks is None:
            if "semantic" not in aux:
                raise DataError(f"sequence {sequence.seq} at {sequence.seq_dir} has no semantic masks; give "
                                "--seg-masks DIR (one label PNG per frame)")
            return cls(MaskFolder(aux["semantic"], LabelSet.cityscapes_ids(), "ids"),
                       "built-in semantic masks (Cityscapes label ids)", sequence.image_size, aux.get("dynamic"),
                       resize_masks=resize_masks)
        labels = LabelSet.from_class_map(class_map) if class_map else None
        return cls(MaskFolder(seg_masks, labels, encoding), f"masks in {seg_masks}", sequence.image_size,
                   resize_masks=resize_masks)

    @property
    def label_set(self) -> LabelSet:
        return self.masks.label_set

    def require(self, frames) -> None:
        """Check that every frame has a mask and decode the first one, so that unknown labels, a
        wrong encoding or another aspect ratio fail before any attribution is computed."""
        frames = list(frames)
        self.masks.require(frames)
        if frames:
            self.labels(frames[0], self.frame_size)

    def labels(self, frame: int, size: tuple[int, int]) -> np.ndarray:
        key = (frame, tuple(size))
        if key not in self._cache:
            mask = self.masks.load(frame, size)
            if mask.source_size != self.frame_size:
                self._check_shape(mask.path, mask.source_size)
            self._cache[key] = mask.values
            while len(self._cache) > MASK_CACHE:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return self._cache[key]

    def _check_shape(self, path: Path, source: tuple[int, int]) -> None:
        """Refuse (or, with ``resize_masks``, note) a mask of another aspect ratio; note one of
        another size but the frames' aspect ratio."""
        (h, w), (h0, w0) = source, self.frame_size
        if same_aspect(source, self.frame_size):
            note = f"masks are {h}x{w} but the frames {h0}x{w0}: resized with nearest neighbour"
        elif self.resize_masks:
            note = (f"masks are {h}x{w} but the frames {h0}x{w0}, another aspect ratio: stretched with "
                    "nearest neighbour (--resize-masks)")
        else:
            raise DataError(f"mask {path} is {w}x{h} pixels but the frames are {w0}x{h0}, another aspect "
                            "ratio; give masks of the frames' shape, or pass --resize-masks "
                            "(resize_masks=True) to stretch them")
        if not any("nearest neighbour" in n for n in self.notes):  # said once a run
            self.notes.append(note)

    def moving(self, frame: int, size: tuple[int, int]) -> np.ndarray:
        """Bool mask of moving (built-in ground truth) or movable (vehicle/person) pixels."""
        if self.dynamic_folder is None:
            return np.isin(self.labels(frame, size), self.movable_values())
        path = self.dynamic_folder / f"{frame:06d}.png"
        try:  # the checked reader: a damaged PNG is refused without libpng's line on stderr
            m = load_label_image(path)
        except DataError:
            raise DataError(f"moving-object mask {path} is missing or unreadable; regenerate the built-in "
                            "data (delete its cache folder)") from None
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
