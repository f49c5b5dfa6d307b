"""Saliency overlays as in the paper: the intensity of red is |attribution|, drawn over the
original frame at its native resolution. Pure numpy / OpenCV; nothing here knows of models.

Colour order is explicit: every function takes and returns RGB uint8; only the writers convert
to OpenCV's BGR at the file boundary.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

RED_RGB = np.array([255.0, 0.0, 0.0], np.float32)


def to_native(saliency: np.ndarray, native_hw: tuple[int, int]) -> np.ndarray:
    """Upsample a map from the network input size to the frame's native (H, W), bilinearly."""
    h, w = native_hw
    if saliency.shape == (h, w):
        return saliency.astype(np.float32)
    return cv2.resize(saliency.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)


def shared_clip(maps: Iterable[np.ndarray], percentile: float = 99.0) -> float:
    """One colour scale for a whole set of maps (a frame range, several models): the given
    percentile of all their values, so that equal red means equal attribution everywhere."""
    values = np.concatenate([np.asarray(m, np.float32).ravel() for m in maps])
    clip = float(np.percentile(values, percentile)) if values.size else 0.0
    return clip if clip > 0 else float(values.max(initial=0.0)) or 1.0


class StreamingClip:
    """:func:`shared_clip` of maps that arrive one at a time: the exact percentile from the
    largest values only (the maps of a long run never are in memory together). numpy has no
    streaming percentile, and an approximate one would change the colour scale with the run's
    length; the top ``(1 - q)`` share of ``n_values`` holds every value the percentile reads."""

    def __init__(self, n_values: int, percentile: float = 99.0) -> None:
        self.n, self.q = int(n_values), float(percentile)
        pos = self.q / 100.0 * (self.n - 1)
        self._k = min(self.n, int(np.ceil(self.n - pos)) + 1)  # ranks from the top that matter
        self._top = np.empty(0, np.float32)
        self._seen = 0
        self._max = 0.0

    def add(self, m: np.ndarray) -> None:
        v = np.asarray(m, np.float32).ravel()
        self._seen += v.size
        if v.size:
            self._max = max(self._max, float(v.max()))
        both = np.concatenate([self._top, v])
        if both.size > self._k:
            both = np.partition(both, both.size - self._k)[both.size - self._k:]
        self._top = both

    def value(self) -> float:
        if self._seen != self.n:
            raise ValueError(f"StreamingClip expected {self.n} values and saw {self._seen}")
        if self.n == 0:
            return 1.0
        top = np.sort(self._top)  # ascending: top[j] is the value at rank n - k + j
        pos = self.q / 100.0 * (self.n - 1)
        lo = int(np.floor(pos))
        frac = pos - lo
        a = float(top[lo - (self.n - len(top))])
        b = float(top[min(lo + 1, self.n - 1) - (self.n - len(top))])
        clip = a + (b - a) * frac
        return clip if clip > 0 else self._max or 1.0


BLUE_RGB = np.array([30.0, 90.0, 255.0], np.float32)


def _blend(rgb: np.ndarray, saliency: np.ndarray, clip: float, strength: float, desaturate: float,
           signed: bool) -> np.ndarray:
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError("rgb must be an (H, W, 3) uint8 RGB image")
    sal = to_native(saliency, rgb.shape[:2])
    img = rgb.astype(np.float32)
    gray = img.mean(axis=2, keepdims=True)
    base = (img * (1 - desaturate) + gray * desaturate) * 0.85
    a = np.clip(np.abs(sal) / max(clip, 1e-30), 0.0, 1.0)[..., None] * strength
    colour = np.where(sal[..., None] >= 0, RED_RGB, BLUE_RGB) if signed else RED_RGB
    return np.clip(base * (1 - a) + colour * a, 0, 255).astype(np.uint8)


def red_overlay(rgb: np.ndarray, saliency: np.ndarray, clip: float, strength: float = 0.9,
                desaturate: float = 0.6) -> np.ndarray:
    """Blend red into a desaturated frame with opacity |saliency| / clip (clipped to 1)."""
    return _blend(rgb, saliency, clip, strength, desaturate, signed=False)


def signed_overlay(rgb: np.ndarray, signed: np.ndarray, clip: float, strength: float = 0.9,
                   desaturate: float = 0.6) -> np.ndarray:
    """Red where the map is positive (evidence for more of the target), blue where negative
    (evidence for less), opacity |map| / clip, over a desaturated frame."""
    return _blend(rgb, signed, clip, strength, desaturate, signed=True)


_FONT, _SCALE, _MARGIN = cv2.FONT_HERSHEY_SIMPLEX, 0.5, 6


def wrap_caption(text: str, width: int) -> list[str]:
    """The lines of ``text`` (split at its newlines), each broken at spaces so that it fits
    ``width`` pixels in the caption font; a word longer than the width is cut by characters."""
    room = max(width - 2 * _MARGIN, 1)

    def fits(s: str) -> bool:
        return cv2.getTextSize(s, _FONT, _SCALE, 1)[0][0] <= room

    out: list[str] = []
    for para in text.split("\n"):
        line = ""
        for word in para.split(" "):
            trial = f"{line} {word}" if line else word
            if fits(trial):
                line = trial
                continue
            if line:
                out.append(line)
            while not fits(word) and len(word) > 1:  # a single word wider than the panel
                cut = max(k for k in range(1, len(word) + 1) if fits(word[:k]) or k == 1)
                out.append(word[:cut])
                word = word[cut:]
            line = word
        out.append(line)
    return out


def label_image(rgb: np.ndarray, text: str, height: int = 22, lines: int | None = None) -> np.ndarray:
    """Add a caption strip above an RGB image, a line of ``height`` pixels for each line of
    ``text`` wrapped to the image's width (at least ``lines``)."""
    parts = wrap_caption(text, rgb.shape[1])
    n = max(len(parts), lines or 1)
    strip = np.full((height * n, rgb.shape[1], 3), 255, np.uint8)
    for k, line in enumerate(parts):
        cv2.putText(strip, line, (_MARGIN, height * (k + 1) - 7), _FONT, _SCALE, (20, 20, 20), 1, cv2.LINE_AA)
    return np.vstack([strip, rgb])


def side_by_side(panels: Sequence[tuple[str, np.ndarray]], gap: int = 6) -> np.ndarray:
    """Captioned RGB panels in a row (AVO | DeepVO ...), padded to one height; every caption
    is wrapped to its panel's width, so that no number is cut at the edge."""
    lines = max(len(wrap_caption(title, img.shape[1])) for title, img in panels)
    captioned = [label_image(img, title, lines=lines) for title, img in panels]
    h = max(p.shape[0] for p in captioned)
    out = []
    for k, p in enumerate(captioned):
        if p.shape[0] < h:
            p = np.vstack([p, np.full((h - p.shape[0], p.shape[1], 3), 255, np.uint8)])
        out.append(p)
        if k < len(captioned) - 1:
            out.append(np.full((h, gap, 3), 255, np.uint8))
    return np.hstack(out)


def stack_rows(rows: Sequence[np.ndarray], gap: int = 6) -> np.ndarray:
    w = max(r.shape[1] for r in rows)
    out = []
    for k, r in enumerate(rows):
        if r.shape[1] < w:
            r = np.hstack([r, np.full((r.shape[0], w - r.shape[1], 3), 255, np.uint8)])
        out.append(r)
        if k < len(rows) - 1:
            out.append(np.full((gap, w, 3), 255, np.uint8))
    return np.vstack(out)


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def write_animation(path: str | Path, frames: Sequence[np.ndarray], fps: float = 5.0) -> Path:
    """An animated GIF (cv2.Animation) or MP4 (cv2.VideoWriter, mp4v) of RGB frames."""
    path = Path(path)
    if not frames:
        raise ValueError("no frames to animate")
    bgr = [cv2.cvtColor(f, cv2.COLOR_RGB2BGR) for f in frames]
    if path.suffix.lower() == ".gif":
        anim = cv2.Animation()
        anim.frames = bgr
        anim.durations = [int(round(1000 / fps))] * len(bgr)
        if not cv2.imwriteanimation(str(path), anim):
            raise OSError(f"could not write {path}")
    elif path.suffix.lower() == ".mp4":
        h, w = bgr[0].shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise OSError(f"OpenCV cannot write MP4 here ({path}); write a .gif instead")
        for f in bgr:
            writer.write(f)
        writer.release()
    else:
        raise ValueError(f"animation must be .gif or .mp4, not {path.suffix}")
    return path
