"""Label sets for segmentation masks: the Cityscapes table (label ids, as KITTI semantics also
uses, and train ids) and user class maps for other label sets.

A :class:`LabelSet` maps the integer *values* stored in a mask to named classes. The same
Cityscapes classes appear in two sets, because masks come either as label ids (0..33) or as
train ids (0..18, 255 = void).

Class map schema (JSON), for any other label set::

    {
      "name": "my-labels",                      # optional; default: the file stem
      "classes": [
        {"value": 0, "name": "road", "color": [128, 64, 128]},
        {"value": 1, "name": "car", "color": [0, 0, 142], "category": "vehicle"},
        {"value": 255, "name": "void", "ignore": true}
      ]
    }

``value`` (integer 0..65535) and ``name`` are required and unique; ``color`` ([R, G, B], 0..255,
unique) is needed only to read colour masks; ``category`` defaults to the name and ``ignore``
to false.
"""

from __future__ import annotations

import colorsys
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from avo_xai.errors import DataError

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Label:
    """One row of the Cityscapes label table (``ignore`` is Cityscapes' ignoreInEval)."""

    id: int
    train_id: int
    name: str
    category: str
    color: RGB
    ignore: bool


# The Cityscapes table (cityscapesScripts labels.py); KITTI semantics uses the same ids.
CITYSCAPES_LABELS: tuple[Label, ...] = tuple(Label(*row) for row in (
    (0, 255, "unlabeled", "void", (0, 0, 0), True),
    (1, 255, "ego vehicle", "void", (0, 0, 0), True),
    (2, 255, "rectification border", "void", (0, 0, 0), True),
    (3, 255, "out of roi", "void", (0, 0, 0), True),
    (4, 255, "static", "void", (0, 0, 0), True),
    (5, 255, "dynamic", "void", (111, 74, 0), True),
    (6, 255, "ground", "void", (81, 0, 81), True),
    (7, 0, "road", "flat", (128, 64, 128), False),
    (8, 1, "sidewalk", "flat", (244, 35, 232), False),
    (9, 255, "parking", "flat", (250, 170, 160), True),
    (10, 255, "rail track", "flat", (230, 150, 140), True),
    (11, 2, "building", "construction", (70, 70, 70), False),
    (12, 3, "wall", "construction", (102, 102, 156), False),
    (13, 4, "fence", "construction", (190, 153, 153), False),
    (14, 255, "guard rail", "construction", (180, 165, 180), True),
    (15, 255, "bridge", "construction", (150, 100, 100), True),
    (16, 255, "tunnel", "construction", (150, 120, 90), True),
    (17, 5, "pole", "object", (153, 153, 153), False),
    (18, 255, "polegroup", "object", (153, 153, 153), True),
    (19, 6, "traffic light", "object", (250, 170, 30), False),
    (20, 7, "traffic sign", "object", (220, 220, 0), False),
    (21, 8, "vegetation", "nature", (107, 142, 35), False),
    (22, 9, "terrain", "nature", (152, 251, 152), False),
    (23, 10, "sky", "sky", (70, 130, 180), False),
    (24, 11, "person", "human", (220, 20, 60), False),
    (25, 12, "rider", "human", (255, 0, 0), False),
    (26, 13, "car", "vehicle", (0, 0, 142), False),
    (27, 14, "truck", "vehicle", (0, 0, 70), False),
    (28, 15, "bus", "vehicle", (0, 60, 100), False),
    (29, 255, "caravan", "vehicle", (0, 0, 90), True),
    (30, 255, "trailer", "vehicle", (0, 0, 110), True),
    (31, 16, "train", "vehicle", (0, 80, 100), False),
    (32, 17, "motorcycle", "vehicle", (0, 0, 230), False),
    (33, 18, "bicycle", "vehicle", (119, 11, 32), False),
    (-1, -1, "license plate", "vehicle", (0, 0, 142), True),
))

TRAIN_ID_VOID = 255


@dataclass(frozen=True)
class LabelClass:
    """One class of a label set: the mask ``value`` that marks it, and how to show it.
    ``color`` is None for class-map classes given without one."""

    value: int
    name: str
    category: str
    color: RGB | None
    ignore: bool = False


class LabelSet:
    """Named classes keyed by the integer value a mask stores for them."""

    def __init__(self, name: str, classes: Iterable[LabelClass]) -> None:
        self.name = name
        self.classes: tuple[LabelClass, ...] = tuple(classes)
        self.by_id: dict[int, LabelClass] = {}  # keyed by mask value (the id in this set)
        self.by_name: dict[str, LabelClass] = {}
        for cls in self.classes:
            if cls.value in self.by_id or cls.name in self.by_name:
                raise ValueError(f"label set {name}: duplicate value {cls.value} or name "
                                 f"{cls.name!r}")
            self.by_id[cls.value] = cls
            self.by_name[cls.name] = cls
        self._palette = _palette_of(self.classes)

    def __repr__(self) -> str:
        return f"LabelSet({self.name!r}, {len(self.classes)} classes)"

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, LabelSet) and self.name == other.name
                and self.classes == other.classes)

    def __hash__(self) -> int:
        return hash((self.name, self.classes))

    @property
    def values(self) -> list[int]:
        return [cls.value for cls in self.classes]

    @property
    def names(self) -> list[str]:
        return [cls.name for cls in self.classes]

    def name_of(self, value: int) -> str:
        """The class name for a mask value; an unknown value raises :class:`DataError`."""
        cls = self.by_id.get(int(value))
        if cls is None:
            raise DataError(f"label value {int(value)} is unknown to label set {self.name}; "
                            "pass a class map (--class-map) that defines it")
        return cls.name

    def class_named(self, name: str) -> LabelClass:
        """The class of that name; an unknown name raises :class:`DataError` listing the known."""
        cls = self.by_name.get(name)
        if cls is None:
            raise DataError(f"class {name!r} is not in label set {self.name}; known classes: "
                            + ", ".join(self.names))
        return cls

    def color_of(self, name: str) -> RGB:
        """Display colour of a class: its own, or (class maps without colours) a fixed one
        derived from its value so figures stay stable across runs."""
        cls = self.class_named(name)
        if cls.color is not None:
            return cls.color
        hue = (cls.value * 0.618033988749895) % 1.0
        r, g, b = colorsys.hsv_to_rgb(hue, 0.65, 0.9)
        return (round(r * 255), round(g * 255), round(b * 255))

    @property
    def palette(self) -> dict[RGB, int]:
        """Colour -> mask value for reading colour masks (exact RGB match). Where classes share
        a colour (Cityscapes: pole/polegroup, car/license plate, the black void classes) the
        colour reads as the first evaluated class, else the first in table order."""
        return dict(self._palette)

    def value_of_color(self, rgb: Iterable[int]) -> int:
        """The mask value of an exact RGB colour; an unknown colour raises :class:`DataError`."""
        key = tuple(int(c) for c in rgb)
        if key not in self._palette:
            raise DataError(f"colour {key} is not in the palette of label set {self.name}; "
                            "pass a class map (--class-map) with that colour")
        return self._palette[key]

    @classmethod
    def cityscapes_ids(cls) -> LabelSet:
        """Cityscapes label ids (also KITTI semantics): values 0..33 (and -1, license plate)."""
        return cls("cityscapes-ids", (LabelClass(lab.id, lab.name, lab.category, lab.color,
                                                 lab.ignore) for lab in CITYSCAPES_LABELS))

    @classmethod
    def cityscapes_train_ids(cls) -> LabelSet:
        """Cityscapes train ids: values 0..18 for the 19 evaluated classes, 255 = void."""
        classes = [LabelClass(lab.train_id, lab.name, lab.category, lab.color, False)
                   for lab in CITYSCAPES_LABELS if 0 <= lab.train_id < TRAIN_ID_VOID]
        classes.append(LabelClass(TRAIN_ID_VOID, "void", "void", (0, 0, 0), True))
        return cls("cityscapes-train-ids", sorted(classes, key=lambda c: c.value))

    @classmethod
    def from_class_map(cls, path: str | os.PathLike) -> LabelSet:
        """Read a user class map (schema in the module docstring); every problem raises a
        one-line :class:`DataError` naming the file."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise DataError(f"class map {path} does not exist; give the path of a JSON class "
                            "map") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise DataError(f"class map {path} cannot be read ({exc})") from None
        except RecursionError:
            raise DataError(f"class map {path} is nested too deeply to be a class map; give a flat JSON object") from None
        except json.JSONDecodeError as exc:
            raise DataError(f"class map {path} is not valid JSON (line {exc.lineno}: {exc.msg})")\
                from None

        def bad(what: str) -> DataError:
            return DataError(f"class map {path}: {what}; expected "
                             '{"classes": [{"value": 0, "name": "road", "color": [R, G, B]}, ...]}')

        if not isinstance(doc, dict) or not isinstance(doc.get("classes"), list) \
                or not doc["classes"]:
            raise bad('needs a non-empty "classes" list')
        name = doc.get("name", path.stem)
        if not isinstance(name, str) or not name:
            raise bad('"name" must be a non-empty string')
        classes: list[LabelClass] = []
        seen_values: set[int] = set()
        seen_names: set[str] = set()
        seen_colors: dict[RGB, str] = {}
        for k, entry in enumerate(doc["classes"]):
            where = f"class #{k}"
            if not isinstance(entry, dict):
                raise bad(f"{where} is not an object")
            value, cname = entry.get("value"), entry.get("name")
            if not _is_int(value) or not 0 <= value <= 65535:
                raise bad(f"{where}: \"value\" must be an integer 0..65535, got {value!r}")
            if not isinstance(cname, str) or not cname:
                raise bad(f"{where}: \"name\" must be a non-empty string")
            if value in seen_values:
                raise bad(f"value {value} appears more than once")
            if cname in seen_names:
                raise bad(f"class name {cname!r} appears more than once")
            color = entry.get("color")
            if color is not None:
                if not (isinstance(color, list) and len(color) == 3
                        and all(_is_int(c) and 0 <= c <= 255 for c in color)):
                    raise bad(f"class {cname!r}: \"color\" must be [R, G, B] integers 0..255")
                color = (int(color[0]), int(color[1]), int(color[2]))
                if color in seen_colors:
                    raise bad(f"classes {seen_colors[color]!r} and {cname!r} share colour {color}")
                seen_colors[color] = cname
            category = entry.get("category", cname)
            ignore = entry.get("ignore", False)
            if not isinstance(category, str) or not isinstance(ignore, bool):
                raise bad(f"class {cname!r}: \"category\" must be a string, \"ignore\" true/false")
            seen_values.add(value)
            seen_names.add(cname)
            classes.append(LabelClass(int(value), cname, category, color, ignore))
        return cls(name, classes)


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _palette_of(classes: tuple[LabelClass, ...]) -> dict[RGB, int]:
    palette: dict[RGB, LabelClass] = {}
    for cls in classes:
        if cls.color is None:
            continue
        held = palette.get(cls.color)
        if held is None or (held.ignore and not cls.ignore):
            palette[cls.color] = cls
    return {rgb: cls.value for rgb, cls in palette.items()}
