"""Frame helpers shared by the sequence readers: frame-range parsing, image loading and the
conversion of an RGB frame to the network's input (RGB float in [0, 1] minus 0.5, FlowNet style).
"""

from __future__ import annotations

import os
import re
import warnings
import zlib
from pathlib import Path

import cv2
import numpy as np

from avo_xai.errors import DataError

#: File endings that count as frame images (case-insensitive).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

_RANGE_RE = re.compile(r"^\s*(\d*)\s*(:)?\s*(\d*)\s*$")


def parse_frame_range(text: str | None, n_frames: int, source: str,
                      where: str | None = None) -> range:
    """Turn ``"START:END"`` (END exclusive), ``"START:"``, ``":END"``, ``"N"`` (one frame) or
    ``None`` (all frames) into a range of frame indices within ``0:n_frames``.

    ``source`` names what the frames belong to ("sequence 07") and ``where`` where they are on
    disk; both appear in the error, which also gives the valid range.
    """
    on_disk = f"0:{n_frames} on disk at {where}" if where else f"0:{n_frames} available"
    if n_frames <= 0:
        raise DataError(f"{source} has no frames ({on_disk}); add frame images first")
    if text is None:
        return range(n_frames)
    match = _RANGE_RE.match(str(text))
    if match is None or (match.group(2) is None and not match.group(1)):
        raise DataError(f"frames {text!r} for {source} is not START:END, START:, :END or a single "
                        f"frame number (non-negative integers, END exclusive; {on_disk})")
    start_text, colon, end_text = match.groups()
    start = int(start_text) if start_text else 0
    if colon is None:
        end = start + 1
    else:
        end = int(end_text) if end_text else n_frames
    shown = str(text).strip()
    if end <= start:
        raise DataError(f"frames {shown} for {source} is empty (END is exclusive and must exceed "
                        f"START); give START:END within {on_disk}")
    if end > n_frames:
        raise DataError(f"frames {shown} out of range for {source} ({on_disk}); "
                        f"give START:END with END <= {n_frames} (END exclusive)")
    return range(start, end)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"


def container_damage(data: np.ndarray) -> str | None:
    """What is wrong with a PNG's or JPEG's container (truncation, a chunk checksum), or None.

    Checked before OpenCV decodes the bytes because libpng reports such damage by printing
    "libpng error: ..." straight to stderr (and OpenCV logs "[ WARN ...]" lines of its own),
    which would stand before our one-line error; OpenCV 4's libjpeg prints "Premature end of
    JPEG file" and returns a half-grey image for a truncated JPEG (OpenCV 5 refuses it without
    a reason). Other bytes are left to OpenCV, which refuses them silently."""
    buf = memoryview(data)
    n = len(buf)
    if bytes(buf[:8]) == _PNG_SIGNATURE:
        pos, first = 8, True
        while True:
            if pos + 12 > n:
                return "truncated: it ends before its IEND chunk"
            length = int.from_bytes(buf[pos:pos + 4], "big")
            kind = bytes(buf[pos + 4:pos + 8])
            if not kind.isalpha() or length > 0x7FFFFFFF:
                return f"garbage where a chunk should start, at byte {pos}"
            if first and kind != b"IHDR":
                return f"its first chunk is {kind.decode('latin-1')}, not IHDR"
            end = pos + 12 + length
            if end > n:
                return f"truncated inside its {kind.decode('latin-1')} chunk"
            if zlib.crc32(buf[pos + 4:pos + 8 + length]) != int.from_bytes(buf[end - 4:end], "big"):
                return f"checksum error in its {kind.decode('latin-1')} chunk at byte {pos}"
            if kind == b"IEND":
                return None
            pos, first = end, False
    if bytes(buf[:2]) == _JPEG_SOI:
        raw = data.tobytes()
        # entropy-coded data cannot hold an unescaped marker, so the image is complete only if
        # an end-of-image marker follows its last start-of-scan (an EXIF thumbnail's EOI comes
        # before the main scan and does not count)
        last_scan = raw.rfind(b"\xff\xda")
        if last_scan < 0 or raw.find(b"\xff\xd9", last_scan) < 0:
            return "a truncated JPEG: no end-of-image marker after its image data"
    return None


def _decode(path: Path) -> np.ndarray:
    """Decode an image file as stored (any depth, any channel count); DataError if unreadable."""
    if not path.is_file():
        raise DataError(f"image {path} does not exist; restore the file or choose frames that "
                        "are on disk")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as err:
        raise DataError(f"cannot read image {path} ({err.strerror}); check its "
                        "permissions") from None
    damage = container_damage(data) if data.size else None
    if damage is not None:
        raise DataError(f"cannot decode image {path} ({damage}); replace it with a valid PNG "
                        "or JPEG")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise DataError(f"cannot decode image {path} (empty, truncated or not an image); "
                        "replace it with a valid PNG or JPEG")
    return image


def load_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image as ``uint8 (H, W, 3)`` in RGB order.

    Gray images are replicated to three channels, an alpha channel is dropped, and 16-bit
    images are scaled to 8 bit (value / 257, rounded) with a warning naming the file. Other
    depths (float, signed) raise :class:`DataError`.
    """
    return read_frame(path)[0]


def read_frame(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """:func:`load_rgb` and the channel count as stored: 1 (gray), 3 (colour) or 4 (with
    alpha), so that a sequence reader can refuse a colour frame among gray ones and vice versa."""
    path = Path(path)
    image = _decode(path)
    if image.dtype == np.uint16:
        warnings.warn(f"{path} is a 16-bit image; scaled to 8 bit (value / 257) for the network",
                      stacklevel=3)
        image = np.round(image.astype(np.float32) / 257.0).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise DataError(f"image {path} has pixel type {image.dtype}; frames must be 8- or 16-bit "
                        "PNG/JPEG, convert it")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        return np.ascontiguousarray(np.repeat(image[:, :, None], 3, axis=2)), 1
    if image.ndim == 3 and image.shape[2] == 3:
        return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB)), 3
    if image.ndim == 3 and image.shape[2] == 4:
        return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)), 4
    raise DataError(f"image {path} has shape {image.shape}; frames must be gray, RGB or RGBA")


def is_colour(channels: int) -> bool:
    """Whether a stored channel count (see :func:`read_frame`) is a colour image."""
    return channels >= 3


def load_label_image(path: str | os.PathLike) -> np.ndarray:
    """Read a label/mask image as stored: ``(H, W)`` integer ids for single-channel files (8 or
    16 bit, never rescaled), or ``(H, W, 3)`` RGB for colour-coded files (alpha dropped)."""
    path = Path(path)
    image = _decode(path)
    if image.dtype not in (np.uint8, np.uint16):
        raise DataError(f"label image {path} has pixel type {image.dtype}; masks must be 8- or "
                        "16-bit PNG, convert it")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB
        return np.ascontiguousarray(cv2.cvtColor(image, code))
    raise DataError(f"label image {path} has shape {image.shape}; masks must be single-channel "
                    "or RGB")


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (height, width), got {size!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"size must be positive (height, width), got {size!r}")
    return h, w


def resize_rgb(rgb: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """Resize an ``(H, W, C)`` image of any dtype to ``size = (h, w)``: cv2.INTER_AREA when
    neither side grows (it averages, so it does not alias), cv2.INTER_LINEAR otherwise;
    ``None`` keeps the size."""
    if size is None:
        return rgb
    h, w = _check_size(size)
    height, width = rgb.shape[:2]
    if (h, w) == (height, width):
        return rgb
    interpolation = cv2.INTER_AREA if h <= height and w <= width else cv2.INTER_LINEAR
    return cv2.resize(rgb, (w, h), interpolation=interpolation)


def to_image(rgb: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """Turn ``uint8 (H, W, 3)`` RGB into ``float32 (3, h, w)`` in [0, 1], resized to ``size =
    (h, w)`` in float (see :func:`resize_rgb`): what every model's ``preprocess`` takes."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected uint8 (H, W, 3) RGB, got {rgb.dtype} {rgb.shape}")
    # resize in float so that averaging is not rounded back to 8 bit
    scaled = rgb.astype(np.float32) * np.float32(1.0 / 255.0)
    return np.ascontiguousarray(np.transpose(resize_rgb(scaled, size), (2, 0, 1)), dtype=np.float32)


def index_frame_files(folder: Path) -> dict[int, Path]:
    """Map frame index -> file for the images in ``folder`` whose stem is a number
    (``000042.png`` -> 42); other files are ignored. Two files for one index raise DataError."""
    found: dict[int, Path] = {}
    for entry in os.scandir(folder):
        name = entry.name
        stem, dot, suffix = name.rpartition(".")
        if not dot or not stem.isdigit() or f".{suffix.lower()}" not in IMAGE_SUFFIXES:
            continue
        if not entry.is_file():
            continue
        index = int(stem)
        if index in found:
            raise DataError(f"{folder} holds two files for frame {index} ({found[index].name}, "
                            f"{name}); keep one")
        found[index] = folder / name
    return dict(sorted(found.items()))
