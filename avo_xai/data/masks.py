"""Segmentation masks: reading one mask PNG into label values, a folder of masks matched to
frames, and the per-class views the consistency analysis needs.

Encodings of a mask file:

- ``"ids"``: single-channel (8- or 16-bit) values of the label set; with no label set given,
  Cityscapes / KITTI semantics label ids.
- ``"train_ids"``: single-channel Cityscapes train ids (0..18, 255 = void).
- ``"palette"``: a colour image (RGB or RGBA) whose colours are the label set's, matched exactly;
  with no label set given, the Cityscapes palette.
- ``"auto"``: colour images are ``"palette"``, single-channel ones ``"ids"``. Train-id masks are
  never guessed (their values overlap label ids); an ids mask holding values that only train ids
  explain fails with a message saying to choose ``"train_ids"``.

Values the label set does not define are never dropped: they raise :class:`DataError` listing
them.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from avo_xai.data.frames import container_damage
from avo_xai.data.labels import LabelSet
from avo_xai.errors import DataError

ENCODINGS = ("auto", "ids", "train_ids", "palette")
_LISTED = 10  # unknown values / missing frames shown before "..."


@dataclass(frozen=True)
class Mask:
    """One mask as label values of ``label_set``, at the size asked for.

    ``resized`` tells whether the file's size (``source_size``, (H, W)) differed from the size
    asked for and the mask was resized with nearest neighbour."""

    path: Path
    values: np.ndarray  # (H, W) int32
    label_set: LabelSet
    resized: bool
    source_size: tuple[int, int]


def default_label_set(encoding: str) -> LabelSet:
    """The label set a mask of that encoding holds when none is given."""
    _check_encoding(encoding)
    if encoding == "train_ids":
        return LabelSet.cityscapes_train_ids()
    return LabelSet.cityscapes_ids()


def read_mask(path: str | os.PathLike, label_set: LabelSet | None = None,
              encoding: str = "auto") -> np.ndarray:
    """Read a mask PNG into an (H, W) int32 array of ``label_set`` values (see the module
    docstring for ``encoding``). Unreadable files, a wrong channel count and values or colours
    unknown to the label set raise :class:`DataError` naming the file."""
    label_set = _resolve_label_set(label_set, encoding)
    path = Path(path)
    return _decode(path, _read_image(path), label_set, encoding)


def same_aspect(size: tuple[int, int], other: tuple[int, int]) -> bool:
    """Whether two (H, W) sizes have one aspect ratio up to the rounding of a resize (a pixel
    either way), so that a nearest-neighbour resize scales without stretching."""
    (h, w), (h0, w0) = size, other
    return abs(h * w0 - w * h0) <= h0 + w0


def resize_nearest(values: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a label array to (H, W) with nearest neighbour (pixel-centre sampling), so that
    only labels already present appear."""
    height, width = size
    if values.shape == (height, width):
        return values
    out = cv2.resize(values.astype(np.int32), (int(width), int(height)),
                     interpolation=cv2.INTER_NEAREST_EXACT)
    return out.reshape(height, width)


class MaskFolder:
    """A folder of mask PNGs, one per frame.

    Frames are matched by index (KITTI names: ``000123.png`` is frame 123; any all-digit stem
    counts) or, for a frame given as a string, by exact file stem. The encoding is fixed for the
    whole folder: ``"auto"`` is decided by the first mask loaded."""

    def __init__(self, folder: str | os.PathLike, label_set: LabelSet | None = None,
                 encoding: str = "auto") -> None:
        self.folder = Path(folder)
        self.label_set = _resolve_label_set(label_set, encoding)
        self.encoding = encoding
        if not self.folder.is_dir():
            raise DataError(f"masks folder {self.folder} does not exist; give a folder of "
                            "mask PNGs, one per frame")
        self._by_stem = {p.stem: p for p in sorted(self.folder.iterdir())
                         if p.suffix.lower() == ".png" and p.is_file()}
        if not self._by_stem:
            raise DataError(f"masks folder {self.folder} holds no .png files; give a folder of "
                            "mask PNGs, one per frame")
        self._by_index: dict[int, Path] = {}
        for stem, p in self._by_stem.items():
            if stem.isdigit():
                held = self._by_index.setdefault(int(stem), p)
                if held is not p:
                    raise DataError(f"masks {held.name} and {p.name} in {self.folder} are both "
                                    f"frame {int(stem)}; keep one")

    def __repr__(self) -> str:
        return (f"MaskFolder({str(self.folder)!r}, {len(self._by_stem)} masks, "
                f"{self.label_set.name})")

    @property
    def frames(self) -> list[int]:
        """Frame indices that have a mask (from all-digit file stems), ascending."""
        return sorted(self._by_index)

    @property
    def stems(self) -> list[str]:
        """Stems of all mask files, sorted."""
        return sorted(self._by_stem)

    def class_names(self) -> list[str]:
        return self.label_set.names

    def has(self, frame: int | str) -> bool:
        return self._lookup(frame) is not None

    def path_for(self, frame: int | str) -> Path:
        """The mask file of a frame (index or stem); a missing one raises :class:`DataError`."""
        path = self._lookup(frame)
        if path is None:
            name = compact_frames([frame])
            raise DataError(f"masks folder {self.folder} has no mask for frame {name}; add "
                            f"{name}.png or choose frames that have masks")
        return path

    def require(self, frames: Iterable[int | str]) -> None:
        """Check that every frame has a mask; the error lists the missing ones compactly."""
        frames = list(frames)
        missing = [f for f in frames if self._lookup(f) is None]
        if missing:
            raise DataError(f"masks folder {self.folder} lacks masks for {len(missing)} of "
                            f"{len(frames)} frames: {compact_frames(missing)}; add them or "
                            "choose a frame range that has masks")

    def load(self, frame: int | str, size: tuple[int, int] | None = None) -> Mask:
        """The mask of a frame as label values, resized with nearest neighbour to ``size``
        (H, W) when given and different (``Mask.resized`` says so)."""
        path = self.path_for(frame)
        image = _read_image(path)
        if self.encoding == "auto":
            self.encoding = "palette" if image.ndim == 3 else "ids"
        values = _decode(path, image, self.label_set, self.encoding)
        source = (int(values.shape[0]), int(values.shape[1]))
        resized = size is not None and tuple(size) != source
        if resized:
            values = resize_nearest(values, size)
        return Mask(path=path, values=values, label_set=self.label_set, resized=resized,
                    source_size=source)

    def _lookup(self, frame: int | str) -> Path | None:
        if isinstance(frame, (int, np.integer)) and not isinstance(frame, bool):
            return self._by_index.get(int(frame))
        return self._by_stem.get(str(frame))


def compact_frames(frames: Sequence[int | str]) -> str:
    """Frames as a short list: runs of consecutive indices become ``000103-000105``; names are
    listed as they are; at most a few items, then the count of the rest."""
    runs: list[list[int]] = []
    for k in sorted({int(f) for f in frames if isinstance(f, (int, np.integer))}):
        if runs and runs[-1][1] == k - 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    text = [f"{a:06d}" if a == b else f"{a:06d}-{b:06d}" for a, b in runs]
    text += [str(f) for f in frames if not isinstance(f, (int, np.integer))]
    if len(text) > _LISTED:
        return ", ".join(text[:_LISTED]) + f", ... ({len(text) - _LISTED} more)"
    return ", ".join(text)


def class_masks(mask: np.ndarray, label_set: LabelSet) -> dict[str, np.ndarray]:
    """Boolean (H, W) masks of the classes present in ``mask``, in the label set's order."""
    present = set(np.unique(mask).tolist())
    return {cls.name: mask == cls.value for cls in label_set.classes if cls.value in present}


def area_shares(mask: np.ndarray, label_set: LabelSet,
                names: Iterable[str] | None = None) -> dict[str, float]:
    """Fraction of the mask's pixels in each class: the classes present when ``names`` is None,
    else exactly the named classes (0.0 when absent; an unknown name raises DataError)."""
    total = mask.size
    values, counts = np.unique(mask, return_counts=True)
    count_of = dict(zip(values.tolist(), counts.tolist()))
    if names is None:
        chosen = [cls for cls in label_set.classes if cls.value in count_of]
    else:
        chosen = [label_set.class_named(n) for n in names]
    return {cls.name: (count_of.get(cls.value, 0) / total if total else 0.0) for cls in chosen}


def _check_encoding(encoding: str) -> None:
    if encoding not in ENCODINGS:
        raise ValueError(f"mask encoding {encoding!r}; choose one of {', '.join(ENCODINGS)}")


def _resolve_label_set(label_set: LabelSet | None, encoding: str) -> LabelSet:
    _check_encoding(encoding)
    if label_set is None:
        return default_label_set(encoding)
    if encoding == "train_ids" and label_set != LabelSet.cityscapes_train_ids():
        raise ValueError(f"the train_ids encoding means Cityscapes train ids, not label set "
                         f"{label_set.name}; use encoding 'ids' for that set's values")
    return label_set


def _read_image(path: Path) -> np.ndarray:
    """The image as stored: (H, W) gray, or (H, W, 3) RGB with any alpha channel dropped."""
    if not path.is_file():
        raise DataError(f"mask {path} does not exist; check the masks folder")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as err:
        raise DataError(f"mask {path} cannot be read ({err.strerror}); check its "
                        "permissions") from None
    # a damaged PNG is refused before OpenCV sees it: libpng would print its complaint on stderr
    damage = container_damage(data) if data.size else "empty file"
    if damage is not None:
        raise DataError(f"mask {path} cannot be read as an image ({damage}); replace or "
                        "remove it")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise DataError(f"mask {path} cannot be read as an image (corrupt or not a PNG); "
                        "replace or remove it")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3:
        if image.shape[2] not in (3, 4):
            raise DataError(f"mask {path} has {image.shape[2]} channels; a mask is single-channel "
                            "label values or an RGB(A) colour image")
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB)
    if image.dtype not in (np.uint8, np.uint16):
        raise DataError(f"mask {path} has {image.dtype} pixels; a mask holds 8- or 16-bit "
                        "integers")
    return image


def _decode(path: Path, image: np.ndarray, label_set: LabelSet, encoding: str) -> np.ndarray:
    is_colour = image.ndim == 3
    if encoding == "auto":
        encoding = "palette" if is_colour else "ids"
    if encoding == "palette":
        if not is_colour:
            raise DataError(f"mask {path} is single-channel but the palette encoding needs a "
                            "colour image; choose the ids or train_ids encoding")
        return _decode_palette(path, image, label_set)
    if is_colour:
        if not (np.array_equal(image[..., 0], image[..., 1])
                and np.array_equal(image[..., 0], image[..., 2])):
            raise DataError(f"mask {path} is a colour image but the {encoding} encoding needs "
                            "single-channel label values; choose the palette encoding")
        image = image[..., 0]
    values = image.astype(np.int32)
    _check_known(path, values, label_set)
    return values


def _decode_palette(path: Path, rgb: np.ndarray, label_set: LabelSet) -> np.ndarray:
    if rgb.dtype != np.uint8:
        raise DataError(f"mask {path} is a 16-bit colour image; palette masks are 8-bit RGB")
    keys = (rgb[..., 0].astype(np.int64) << 16) | (rgb[..., 1].astype(np.int64) << 8) \
        | rgb[..., 2].astype(np.int64)
    colours, inverse = np.unique(keys.ravel(), return_inverse=True)
    palette = {(r << 16) | (g << 8) | b: v for (r, g, b), v in label_set.palette.items()}
    unknown = [c for c in colours.tolist() if c not in palette]
    if unknown:
        shown = ", ".join(str(((c >> 16) & 255, (c >> 8) & 255, c & 255))
                          for c in unknown[:_LISTED])
        more = f" ... ({len(unknown)} in all)" if len(unknown) > _LISTED else ""
        if np.array_equal(rgb[..., 0], rgb[..., 1]) and np.array_equal(rgb[..., 0], rgb[..., 2]):
            # a single-channel label image saved as RGB: its colours are label values
            raise DataError(f"mask {path} holds colours {shown}{more} (RGB) not in the palette of "
                            f"{label_set.name}, and its three channels are equal: it looks like "
                            "label values saved as RGB; pass --mask-encoding ids (encoding='ids')")
        raise DataError(f"mask {path} holds colours {shown}{more} (RGB) not in the palette of "
                        f"{label_set.name}; pass a class map (--class-map) or fix the masks")
    lut = np.array([palette[c] for c in colours.tolist()], dtype=np.int32)
    return lut[inverse].reshape(rgb.shape[:2])


def _check_known(path: Path, values: np.ndarray, label_set: LabelSet) -> None:
    present = np.unique(values).tolist()
    unknown = [v for v in present if v not in label_set.by_id]
    if not unknown:
        return
    shown = ", ".join(map(str, unknown[:_LISTED])) + (
        f", ... ({len(unknown)} in all)" if len(unknown) > _LISTED else "")
    hint = ""
    train = LabelSet.cityscapes_train_ids()
    if label_set == LabelSet.cityscapes_ids() and all(v in train.by_id for v in present):
        hint = "; its values all are Cityscapes train ids: choose the train_ids encoding"
    raise DataError(f"mask {path} holds label values [{shown}] unknown to {label_set.name}; "
                    f"pass a class map (--class-map) or fix the masks{hint}")
