"""Interventions on the built-in world: the same drive, camera poses and static world, with
some objects removed or frozen in place, re-rendered by the generator. Because the world is a
set of boxes, an edit is exact: what was behind a removed object is rendered, and nothing else
in the frame changes.

An edit turns the boxes of a frame into the boxes of the edited frame. ``remove-moving`` drops
every box that moves independently of the camera at that frame (what the ``dynamic`` masks
mark); ``freeze-moving`` puts each of them where it was one frame earlier, so that the pair
(t-1, t) shows a rigid world (occlusion kept, independent motion gone); ``remove-class`` drops
every box of some Cityscapes classes (parked cars too, for ``car``; the trees, for
``vegetation``); ``remove-object`` drops the boxes of given object ids (what the instance masks
number), one object's causal effect at a time. Edits are named by the CLI's strings
(:func:`parse_edit`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avo_xai.data.labels import CITYSCAPES_LABELS
from avo_xai.data.synthetic import scene as S
from avo_xai.data.synthetic.raycast import cast
from avo_xai.data.synthetic.render import RenderedFrame, shade_frame, shade_pixels
from avo_xai.data.synthetic.scene import Boxes
from avo_xai.data.synthetic.sequence import FAR, SequenceSpec, SyntheticSequence
from avo_xai.data.synthetic.traffic import agent_boxes
from avo_xai.errors import DataError

#: Cityscapes classes the built-in world builds from boxes (the ground, sky and road markings are not)
BOX_CLASSES = {"building": S.BUILDING, "pole": S.POLE, "traffic light": S.TRAFFIC_LIGHT,
               "traffic sign": S.TRAFFIC_SIGN, "vegetation": S.VEGETATION, "person": S.PERSON, "car": S.CAR,
               "truck": S.TRUCK, "bus": S.BUS}
#: the classes that can move, as KITTI masks name them (rider, motorcycle, bicycle, train never occur here)
MOVABLE_CLASSES = ("car", "truck", "bus", "person", "rider", "motorcycle", "bicycle", "train")
_CITYSCAPES = {lab.name: lab.id for lab in CITYSCAPES_LABELS if lab.id >= 0}


@dataclass(frozen=True)
class SceneEdit:
    """An edit: ``kind`` (remove-moving, freeze-moving, remove-class, remove-object), for
    remove-class the Cityscapes class names, for remove-object the object ids."""

    kind: str
    classes: tuple[str, ...] = ()
    objects: tuple[int, ...] = ()

    @property
    def name(self) -> str:
        if self.objects:
            return f"{self.kind}:{','.join(map(str, self.objects))}"
        return f"{self.kind}:{','.join(self.classes)}" if self.classes else self.kind

    @property
    def label_ids(self) -> tuple[int, ...]:
        return tuple(_CITYSCAPES[c] for c in self.classes)

    def boxes(self, world: SyntheticSequence, frame: int) -> Boxes:
        """The boxes of the edited frame ``frame``."""
        boxes = world.boxes_at(frame)
        if self.kind == "remove-moving":
            return boxes.take(np.flatnonzero(~boxes.moving))
        if self.kind == "remove-class":
            return boxes.take(np.flatnonzero(~np.isin(boxes.label, self.label_ids)))
        if self.kind == "remove-object":
            return boxes.take(np.flatnonzero(~np.isin(boxes.obj, self.objects)))
        if self.kind == "freeze-moving":
            if frame == 0 or not boxes.moving.any():
                return boxes
            moving_objects = np.unique(boxes.obj[boxes.moving])
            centre = world.ego.cam_to_map[frame][[0, 2], 3]
            before = agent_boxes(world.agents, frame - 1, centre, FAR)
            kept = boxes.take(np.flatnonzero(~np.isin(boxes.obj, moving_objects)))
            frozen = before.take(np.flatnonzero(np.isin(before.obj, moving_objects)))
            frozen.moving[:] = True  # they move in the world; the pair shows them still
            return Boxes.concat([kept, frozen])
        raise DataError(f"unknown edit {self.kind!r}")

    def affected(self, world: SyntheticSequence, frame: int) -> np.ndarray:
        """Ids of the objects the edit removes or moves at ``frame`` (those whose pixels change)."""
        boxes = world.boxes_at(frame)
        if self.kind == "remove-class":
            hit = np.isin(boxes.label, self.label_ids)
        elif self.kind == "remove-object":
            hit = np.isin(boxes.obj, self.objects)
        elif self.kind == "freeze-moving" and frame == 0:
            hit = np.zeros(len(boxes.obj), bool)
        else:
            hit = boxes.moving
        return np.unique(boxes.obj[hit])

    def render_over(self, world: SyntheticSequence, frame: int, original: np.ndarray,
                    pixels: np.ndarray) -> np.ndarray:
        """Frame ``frame`` as the edit leaves it, where only ``pixels`` (an (H, W) bool mask: the
        removed objects' pixels, for a removal) can differ from ``original`` (its RGB): those rays
        alone are cast and shaded, the rest copied. A removal reveals what was behind the objects
        and changes nothing else (no shadows, no reflections), so this equals :meth:`render`."""
        out = original.copy()
        flat = np.flatnonzero(pixels)
        if not len(flat):
            return out
        boxes = self.boxes(world, frame)
        cam_to_map = world.ego.cam_to_map[frame]
        only = np.zeros(pixels.size, bool)
        only[flat] = True
        hits = cast(cam_to_map, world.camera, world._rays, boxes, FAR, only=only)
        out.reshape(-1, 3)[flat] = shade_pixels(world.shader, hits, boxes, cam_to_map, world._rays,
                                                float(world.exposure[frame]), flat)
        return out

    def render(self, world: SyntheticSequence, frame: int) -> RenderedFrame:
        """Frame ``frame`` of ``world`` as the edit leaves it (the renderer of the world itself)."""
        boxes = self.boxes(world, frame)
        cam_to_map = world.ego.cam_to_map[frame]
        hits = cast(cam_to_map, world.camera, world._rays, boxes, FAR)
        return shade_frame(world.shader, hits, boxes, cam_to_map, world._rays, float(world.exposure[frame]))


EDIT_KINDS = ("remove-moving", "freeze-moving", "remove-class")
#: the edit that ``counterfactual`` expands into one ``remove-object`` edit per visible object
EACH_OBJECT = "remove-each-object"
#: the classes whose objects ``remove-each-object`` removes one at a time: every object the world
#: builds from boxes except buildings (removing a facade opens a whole block, not one object)
OBJECT_CLASSES = tuple(c for c in BOX_CLASSES if c != "building")


def parse_edit(text: str) -> SceneEdit:
    """``remove-moving``, ``freeze-moving`` or ``remove-class:NAME[,NAME]`` (Cityscapes names)."""
    text = text.strip()
    kind, _, rest = text.partition(":")
    if kind not in EDIT_KINDS:
        raise DataError(f"--edit {text}: not an edit; give remove-moving, freeze-moving or remove-class:NAME[,NAME] "
                        "(Cityscapes class names, e.g. remove-class:car,truck)")
    if kind != "remove-class":
        if rest:
            raise DataError(f"--edit {text}: {kind} takes no classes; remove-class:NAME does")
        return SceneEdit(kind)
    names = tuple(n.strip().lower() for n in rest.split(",") if n.strip())
    if not names:
        raise DataError(f"--edit {text}: name the classes, e.g. remove-class:car,truck,bus")
    unknown = [n for n in names if n not in _CITYSCAPES]
    if unknown:
        raise DataError(f"--edit {text}: {', '.join(unknown)} {'is' if len(unknown) == 1 else 'are'} not a Cityscapes "
                        f"class; classes: {', '.join(sorted(_CITYSCAPES))}")
    return SceneEdit(kind, names)


def check_builtin_edit(edit: SceneEdit) -> None:
    """An edit the built-in world cannot do (a class it does not build from boxes) is an error."""
    if edit.kind == "remove-class":
        missing = [c for c in edit.classes if c not in BOX_CLASSES and c not in MOVABLE_CLASSES]
        if missing:
            raise DataError(f"--edit {edit.name}: the built-in world draws {', '.join(missing)} on the ground or the "
                            f"sky, not as objects, so it cannot remove them; classes it can remove: "
                            f"{', '.join(BOX_CLASSES)}")


def checked_render(world: SyntheticSequence, sequence, frame: int) -> RenderedFrame:
    """Frame ``frame`` as the generator renders it, checked pixel for pixel against the sequence's
    file: the world must render every frame an effect uses as it is on disk, or an edit would
    compare two worlds (a frame altered after generation would show its alteration as an effect)."""
    rendered = world.render(frame)
    if sequence is not None:
        disk = sequence.load_rgb(frame)
        if disk.shape != rendered.rgb.shape or not np.array_equal(disk, rendered.rgb):
            raise DataError(f"{sequence.frame_path(frame)} (frame {frame}) differs from what the generator renders "
                            f"from {sequence.seq_dir / 'synthetic.json'} (edited files, or another generator); "
                            "regenerate the sequence (avo-xai synth, or delete the built-in data's cache folder)")
    return rendered


def generated_world(seq_dir: str | Path) -> SyntheticSequence:
    """The world a generated sequence folder was rendered from (its ``synthetic.json``), to be
    rendered again with edits; a one-line error for a folder the generator did not write or an
    older generator wrote."""
    from avo_xai.data.synthetic.writer import GENERATOR_VERSION

    seq_dir = Path(seq_dir)
    info = seq_dir / "synthetic.json"
    if not info.is_file():
        raise DataError(f"{seq_dir} has no synthetic.json: it was not rendered by avo-xai's generator, so it cannot "
                        "be re-rendered with an edit; on real data give --seg-masks DIR or --segmenter NAME (the "
                        "removed pixels are then inpainted)")
    try:
        data = json.loads(info.read_text(encoding="utf-8"))
        spec = SequenceSpec(**data["spec"])
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
        raise DataError(f"{info} is not a generator record ({type(err).__name__}: {err}); regenerate the "
                        "sequence (avo-xai synth, or delete the built-in data's cache folder)") from None
    if str(data.get("generator_version")) != GENERATOR_VERSION:
        raise DataError(f"{info} was written by generator version {data.get('generator_version')}, this is version "
                        f"{GENERATOR_VERSION}: the re-rendered frames would differ; regenerate the sequence "
                        "(avo-xai synth, or delete the built-in data's cache folder)")
    return SyntheticSequence(spec)
