"""The objects of a pair, to be removed one at a time: the causal side of attribution.

- :class:`RenderedObjects`: the built-in world (any sequence the generator wrote), whose
  instance masks number its objects; a removal is re-rendered, exact, casting only the removed
  object's rays again, and the renders are cached on disk by world, frame and object;
- :class:`InpaintedObjects`: real frames, whose objects are the connected components of the
  vehicle and person classes of segmentation masks, filled by OpenCV's inpainting (approximate).

Both give, for the pair ending at frame t, its objects (largest first) and the pair without any
one of them or without a whole class.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from avo_xai.data.labels import CITYSCAPES_LABELS
from avo_xai.errors import AvoXaiError

_NAME_OF_ID = {lab.id: lab.name for lab in CITYSCAPES_LABELS if lab.id >= 0}
_ID_OF_NAME = {name: i for i, name in _NAME_OF_ID.items()}
#: the classes whose connected components count as objects on real frames
REAL_OBJECT_CLASSES = ("car", "truck", "bus", "person", "rider", "motorcycle", "bicycle", "train", "caravan",
                       "trailer")
#: connected components smaller than this share of the frame are not objects (mask noise)
MIN_OBJECT_AREA = 1e-4


@dataclass(frozen=True)
class VisibleObject:
    """One object of the pair ending at ``frame``: its id, class, pixels in frames t-1 and t."""

    frame: int
    object_id: int
    object_class: str
    prev: np.ndarray  # (H, W) bool, its pixels in frame t-1
    cur: np.ndarray  # (H, W) bool, in frame t

    @property
    def area(self) -> float:
        """Share of the pair's pixels the object covers (mean over both frames)."""
        return 0.5 * float(self.prev.mean() + self.cur.mean())

    def bounds(self) -> tuple[int, int, int, int]:
        """x_min, x_max, y_min, y_max over both frames (pixels of the frame)."""
        ys, xs = np.nonzero(self.prev | self.cur)
        return int(xs.min()), int(xs.max()), int(ys.min()), int(ys.max())


# -- renders cached on disk --------------------------------------------------------------------------
class RenderCache:
    """Edited frames of a generated world, one PNG per (world, frame, edit) under the avo-xai
    cache folder; an entry that does not decode to the frame's size is rendered again."""

    def __init__(self, seq_dir: Path, root: Path | None = None, enabled: bool = True) -> None:
        from avo_xai.data.builtin import cache_dir
        from avo_xai.data.synthetic.writer import GENERATOR_VERSION

        record = (Path(seq_dir) / "synthetic.json").read_bytes()
        key = hashlib.sha256(GENERATOR_VERSION.encode() + b"\0" + record).hexdigest()[:20]
        self.folder = (root or cache_dir() / "renders") / key
        self.enabled = enabled
        self._warned = False

    def get(self, frame: int, edit: str, shape: tuple[int, ...], make) -> np.ndarray:
        path = self.folder / f"{frame:06d}-{edit.replace(':', '_').replace(',', '+')}.png"
        if self.enabled and path.is_file():
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is not None and img.shape == shape:
                return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        rgb = make()
        if self.enabled:
            self._put(path, rgb)
        return rgb

    def _put(self, path: Path, rgb: np.ndarray) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.png")
            if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise OSError(f"OpenCV could not write {tmp}")
            os.replace(tmp, path)
        except OSError as err:
            if not self._warned:
                warnings.warn(f"the render cache {self.folder} cannot be written ({err}); rendering every edited "
                              "frame afresh", stacklevel=3)
                self._warned = True


class RenderedObjects:
    """The objects of a generated sequence, removed one at a time by re-rendering."""

    exact = True
    method = "exact: re-rendered by the generator without the object (what was behind it is drawn)"

    def __init__(self, sequence, cache: bool = True) -> None:
        from avo_xai.data.synthetic.edits import generated_world

        self.sequence = sequence
        self.world = generated_world(sequence.seq_dir)
        self.renders = RenderCache(sequence.seq_dir, enabled=cache)
        self._originals: dict = {}

    def original(self, frame: int):
        """Frame ``frame`` as the generator renders it, checked against its file on disk (a frame
        altered after generation would show its alteration as an effect); the last few are kept."""
        from avo_xai.data.synthetic.edits import checked_render

        if frame not in self._originals:
            if len(self._originals) >= 4:
                self._originals.pop(next(iter(self._originals)))
            self._originals[frame] = checked_render(self.world, self.sequence, frame)
        return self._originals[frame]

    def objects(self, frame: int) -> list[VisibleObject]:
        """The objects of the pair ending at ``frame`` (every class but buildings), largest first."""
        from avo_xai.data.synthetic.edits import BOX_CLASSES, OBJECT_CLASSES

        wanted = {BOX_CLASSES[c] for c in OBJECT_CLASSES}
        prev, cur = self.original(frame - 1), self.original(frame)
        labels = {}
        for f in (frame - 1, frame):
            boxes = self.world.boxes_at(f)
            labels.update(zip(boxes.obj.tolist(), boxes.label.tolist()))
        ids = np.union1d(np.unique(prev.object_id), np.unique(cur.object_id))
        found = [VisibleObject(frame, int(i), _NAME_OF_ID[labels[int(i)]], prev.object_id == i, cur.object_id == i)
                 for i in ids if i > 0 and labels.get(int(i)) in wanted]
        return sorted(found, key=lambda o: (-o.area, o.object_id))

    def without(self, obj: VisibleObject) -> tuple[np.ndarray, np.ndarray]:
        """Frames t-1 and t without the object (RGB, the frames' size)."""
        from avo_xai.data.synthetic.edits import SceneEdit

        edit = SceneEdit("remove-object", objects=(obj.object_id,))
        return tuple(self._render(f, edit) for f in (obj.frame - 1, obj.frame))

    def without_class(self, frame: int, name: str) -> tuple[np.ndarray, np.ndarray]:
        from avo_xai.data.synthetic.edits import SceneEdit

        edit = SceneEdit("remove-class", (name,))
        return tuple(self._render(f, edit) for f in (frame - 1, frame))

    def class_mask(self, frame: int, name: str) -> np.ndarray:
        """The pixels of Cityscapes class ``name`` in the original frame."""
        return self.original(frame).semantic == _ID_OF_NAME[name]

    def _render(self, frame: int, edit) -> np.ndarray:
        shape = (*self.sequence.image_size, 3)
        original = self.original(frame)  # the world is checked against the disk before any edit of the frame

        def make() -> np.ndarray:  # only the removed objects' rays are cast again
            pixels = np.isin(original.object_id, edit.affected(self.world, frame))
            return edit.render_over(self.world, frame, original.rgb, pixels)

        return self.renders.get(frame, edit.name, shape, make)


class InpaintedObjects:
    """Real frames: objects are connected components of the vehicle and person classes of the
    masks (``segmentation``: a :class:`~avo_xai.analyses.segmentation.SegmentationSource`); a
    removed object is filled by OpenCV's inpainting in both frames (in frame t-1 where a
    component of its class overlaps the object's pixels of frame t, grown a little)."""

    exact = False
    method = "approximate: inpainted (the removed pixels are filled from the pixels around them, not rendered)"

    def __init__(self, sequence, segmentation, dilate: int = 2, radius: int = 5) -> None:
        self.sequence, self.segmentation, self.dilate, self.radius = sequence, segmentation, dilate, radius
        by_name = {c.name.lower(): c.value for c in segmentation.label_set.classes}
        self._values = {c: by_name[c] for c in REAL_OBJECT_CLASSES if c in by_name}
        if not self._values:
            raise AvoXaiError(f"the masks ({segmentation.origin}) have none of the classes whose components are "
                              f"objects ({', '.join(REAL_OBJECT_CLASSES)}); give masks with vehicle and person "
                              "classes, or --class-map to name them")

    def class_mask(self, frame: int, name: str) -> np.ndarray:
        labels = self.segmentation.labels(frame, tuple(self.sequence.image_size))
        return labels == self._values[name] if name in self._values else np.zeros(labels.shape, bool)

    def _components(self, frame: int) -> list[tuple[str, np.ndarray]]:
        out = []
        for name in self._values:
            n, comp = cv2.connectedComponents(self.class_mask(frame, name).astype(np.uint8), connectivity=8)
            for k in range(1, n):
                mask = comp == k
                if mask.mean() >= MIN_OBJECT_AREA:
                    out.append((name, mask))
        return out

    def objects(self, frame: int) -> list[VisibleObject]:
        """The components of frame t, each with the components of its class in frame t-1 that it
        overlaps (grown a little), and the components of frame t-1 that none of them overlaps
        (objects that left the view), numbered in that order, largest first."""
        kernel = np.ones((2 * self.dilate + 1,) * 2, np.uint8)
        before = self._components(frame - 1)
        matched = [False] * len(before)
        found = []
        for name, cur in self._components(frame):
            grown = cv2.dilate(cur.astype(np.uint8), kernel).astype(bool)
            prev = np.zeros_like(cur)
            for j, (other, mask) in enumerate(before):
                if other == name and (mask & grown).any():
                    prev |= mask
                    matched[j] = True
            found.append(VisibleObject(frame, len(found) + 1, name, prev, cur))
        for (name, mask), seen in zip(before, matched):
            if not seen:
                found.append(VisibleObject(frame, len(found) + 1, name, mask, np.zeros_like(mask)))
        return sorted(found, key=lambda o: (-o.area, o.object_id))

    def _fill(self, frame: int, mask: np.ndarray) -> np.ndarray:
        rgb = self.sequence.load_rgb(frame)
        if not mask.any():
            return rgb
        kernel = np.ones((2 * self.dilate + 1,) * 2, np.uint8)
        grown = cv2.dilate(mask.astype(np.uint8), kernel)
        return cv2.inpaint(rgb, grown * 255, self.radius, cv2.INPAINT_TELEA)

    def without(self, obj: VisibleObject) -> tuple[np.ndarray, np.ndarray]:
        return self._fill(obj.frame - 1, obj.prev), self._fill(obj.frame, obj.cur)

    def without_class(self, frame: int, name: str) -> tuple[np.ndarray, np.ndarray]:
        return tuple(self._fill(f, self.class_mask(f, name)) for f in (frame - 1, frame))
