"""OpenCV's own log lines kept out of avo-xai's output.

OpenCV logs a failed read on stderr itself (``[ WARN:0@0.1] global loadsave.cpp ... can't
open/read file``, ``[ERROR:0@0.1] global grfmt_png.cpp ... IHDR chunk shall be first``), and
libpng may print "libpng error: ..." of its own. Where avo-xai reads an image whose failure it
reports in one line of its own, those lines would stand beside (or before) it: the readers here
say nothing and return None instead.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import cv2
import numpy as np


@contextlib.contextmanager
def opencv_quiet() -> Iterator[None]:
    """OpenCV's logging off inside the block (the level before is restored after it)."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None:  # a build without the logging module
        yield
        return
    before = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        logging.setLogLevel(before)


def read_image(path: str | os.PathLike, flags: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
    """``cv2.imread`` without OpenCV's or libpng's lines on stderr: the image, or None where the
    file is missing, unreadable, damaged or not an image (the caller says so in its own words)."""
    from avo_xai.data.frames import container_damage

    try:
        data = np.fromfile(os.fspath(path), dtype=np.uint8)
    except (OSError, ValueError):
        return None
    if not data.size or container_damage(data) is not None:  # libpng would print its complaint
        return None
    with opencv_quiet():
        return cv2.imdecode(data, flags)


__all__ = ["opencv_quiet", "read_image"]
