"""Interventions on the input: a frame pair as it would look with some objects removed or frozen.

An intervention gives, for frame t, the edited pair (t-1, t) and, where it can edit every frame,
each edited frame for a context run from the sequence start. Two come with avo-xai:

- :class:`RenderedIntervention`: the built-in world (any sequence the generator wrote) rendered
  again with a :class:`~avo_xai.data.synthetic.edits.SceneEdit`. Exact: the same drive, camera
  and static world, with what was behind a removed object rendered.
- :class:`InpaintedIntervention`: real frames whose pixels of some classes (from segmentation
  masks) are filled by OpenCV's inpainting. Approximate: the fill is a plausible surface, not
  what was there, and the report says so with the area filled.

A user's own intervention is any object with the members of :class:`Intervention`.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from avo_xai.data.synthetic.edits import SceneEdit, check_builtin_edit, checked_render, generated_world
from avo_xai.errors import DataError

MaskFn = Callable[[int, tuple[int, int]], np.ndarray]

#: frames each intervention keeps rendered (each frame serves two pairs)
FRAME_CACHE = 8
#: OpenCV inpainting: the neighbourhood radius (pixels) and how far the mask grows first, so that
#: the anti-aliased rim of an object is filled too
INPAINT_RADIUS = 5
INPAINT_DILATE = 2


@dataclass(frozen=True)
class EditedFrame:
    """One frame as the intervention leaves it: RGB (H, W, 3) uint8 at the frame's size,
    ``changed`` (H, W) bool, the pixels of the objects it removed or moved (where the frame may
    differ), and for a re-rendered frame its label ids and moving-object mask."""

    rgb: np.ndarray
    changed: np.ndarray
    semantic: np.ndarray | None = None
    dynamic: np.ndarray | None = None


@runtime_checkable
class Intervention(Protocol):
    """What the counterfactual analysis asks of an intervention."""

    name: str  # the edit, as the CLI names it (remove-moving, remove-class:car, ...)
    method: str  # how the frames are made, in words ("exact: re-rendered ..." or "approximate: ...")
    exact: bool

    def pair(self, frame: int) -> tuple[EditedFrame, EditedFrame]:
        """The edited frames t-1 and t of the pair that ends at ``frame``."""

    def frame(self, frame: int) -> EditedFrame:
        """Frame ``frame`` edited, for a context run in the edited world; raises
        :class:`DataError` where the edit is defined per pair only."""

    @property
    def edits_context(self) -> bool:
        """Whether :meth:`frame` edits any frame (``--context edited`` works)."""


class _FrameCache:
    def __init__(self, make: Callable[[int], EditedFrame]) -> None:
        self._make, self._items = make, OrderedDict()

    def __call__(self, frame: int) -> EditedFrame:
        if frame not in self._items:
            self._items[frame] = self._make(frame)
            while len(self._items) > FRAME_CACHE:
                self._items.popitem(last=False)
        self._items.move_to_end(frame)
        return self._items[frame]


class RenderedIntervention:
    """A :class:`SceneEdit` of a generated sequence, rendered by the generator itself."""

    exact = True
    method = "exact: re-rendered by the generator with the same seed (what was behind a removed object is drawn)"

    def __init__(self, world, edit: SceneEdit, sequence=None) -> None:
        check_builtin_edit(edit)
        self.world, self.edit, self.sequence = world, edit, sequence
        self.name = edit.name
        self._edited = _FrameCache(self._render_edited)
        self._original = _FrameCache(self._render_original)

    @classmethod
    def for_sequence(cls, sequence, edit: SceneEdit) -> RenderedIntervention:
        """The intervention on a sequence folder the generator wrote (one-line error otherwise)."""
        return cls(generated_world(sequence.seq_dir), edit, sequence)

    @property
    def edits_context(self) -> bool:
        return self.edit.kind != "freeze-moving"

    def _render_original(self, frame: int):
        """Frame ``frame`` as the generator renders it, checked against the file on disk."""
        return checked_render(self.world, self.sequence, frame)

    def _render_edited(self, frame: int) -> EditedFrame:
        original = self._original(frame)  # checked against the disk before the edit is rendered
        ids = self.edit.affected(self.world, frame)
        edited = self.edit.render(self.world, frame)
        changed = np.isin(original.object_id, ids) | np.isin(edited.object_id, ids)
        return EditedFrame(edited.rgb, changed, edited.semantic, edited.dynamic)

    def original(self, frame: int) -> EditedFrame:
        """Frame ``frame`` as the generator renders it (no edit; ``changed`` is empty)."""
        fr = self._original(frame)
        return EditedFrame(fr.rgb, np.zeros(fr.rgb.shape[:2], bool), fr.semantic, fr.dynamic)

    def frame(self, frame: int) -> EditedFrame:
        if not self.edits_context:
            raise DataError(f"--edit {self.name} is defined for a pair (the objects of frame t stay where they were "
                            "in frame t-1), not for a whole sequence; use --context original")
        return self._edited(frame)

    def pair(self, frame: int) -> tuple[EditedFrame, EditedFrame]:
        if frame < 1:
            raise DataError(f"frame {frame} has no previous frame; start the range at 1")
        if self.edit.kind == "freeze-moving":
            return self.original(frame - 1), self._edited(frame)
        return self._edited(frame - 1), self._edited(frame)


class InpaintedIntervention:
    """Real frames with the pixels ``removed(frame, size)`` marks filled by OpenCV's inpainting
    (Telea's fast marching method): approximate, the report says so and gives the area."""

    exact = False
    method = (f"approximate: inpainted (OpenCV, Telea, radius {INPAINT_RADIUS} px, mask grown by "
              f"{INPAINT_DILATE} px)")

    def __init__(self, sequence, removed: MaskFn, name: str, what: str) -> None:
        self.sequence, self.removed, self.name, self.what = sequence, removed, name, what
        self._frames = _FrameCache(self._inpaint)

    edits_context = True

    def _inpaint(self, frame: int) -> EditedFrame:
        rgb = self.sequence.load_rgb(frame)
        mask = np.asarray(self.removed(frame, rgb.shape[:2]), bool)
        if INPAINT_DILATE and mask.any():
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * INPAINT_DILATE + 1,) * 2)
            mask = cv2.dilate(mask.astype(np.uint8), kernel) > 0
        if not mask.any():
            return EditedFrame(rgb, mask)
        filled = cv2.inpaint(np.ascontiguousarray(rgb), mask.astype(np.uint8), INPAINT_RADIUS, cv2.INPAINT_TELEA)
        return EditedFrame(filled, mask)

    def frame(self, frame: int) -> EditedFrame:
        return self._frames(frame)

    def pair(self, frame: int) -> tuple[EditedFrame, EditedFrame]:
        if frame < 1:
            raise DataError(f"frame {frame} has no previous frame; start the range at 1")
        return self._frames(frame - 1), self._frames(frame)


def inpainted_intervention(sequence, edit: SceneEdit, segmentation) -> InpaintedIntervention:
    """The inpainted form of ``edit`` on real frames with ``segmentation`` (a
    :class:`~avo_xai.analyses.segmentation.SegmentationSource`): ``remove-class`` removes the
    classes of its masks, ``remove-moving`` the pixels its moving mask marks (ground-truth
    motion where it has it, else the vehicle and person classes); ``freeze-moving`` needs the
    world re-rendered."""
    if edit.kind == "freeze-moving":
        raise DataError("--edit freeze-moving moves objects back to where they were a frame earlier, which only the "
                        "built-in world can render; on real frames use remove-moving or remove-class:NAME")
    if segmentation is None:
        raise DataError(f"--edit {edit.name} on real frames needs masks of what to remove: give --seg-masks DIR (one "
                        "label PNG per frame) or --segmenter NAME")
    if edit.kind == "remove-moving":
        return InpaintedIntervention(sequence, segmentation.moving, edit.name, segmentation.moving_origin)
    by_name = {c.name.lower(): c.value for c in segmentation.label_set.classes}
    missing = [c for c in edit.classes if c not in by_name]
    if missing:
        raise DataError(f"--edit {edit.name}: the masks ({segmentation.origin}) have no class "
                        f"{', '.join(missing)}; their classes: {', '.join(sorted(by_name))}")
    values = [by_name[c] for c in edit.classes]

    def removed(frame: int, size: tuple[int, int]) -> np.ndarray:
        return np.isin(segmentation.labels(frame, size), values)

    return InpaintedIntervention(sequence, removed, edit.name, f"the classes {', '.join(edit.classes)} of the "
                                 f"{segmentation.origin}")


def intervention_for(sequence, edit: SceneEdit, segmentation=None):
    """The exact intervention on a sequence the generator wrote (masks are not needed: the world
    knows its objects), the inpainted one with ``segmentation`` on other data."""
    if (sequence.seq_dir / "synthetic.json").is_file():
        return RenderedIntervention.for_sequence(sequence, edit)
    return inpainted_intervention(sequence, edit, segmentation)


__all__ = ["EditedFrame", "InpaintedIntervention", "Intervention", "RenderedIntervention", "inpainted_intervention",
           "intervention_for"]
