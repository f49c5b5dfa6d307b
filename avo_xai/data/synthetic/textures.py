"""Procedural, tileable textures with mip pyramids, sampled in world units.

Textures are fixed to world surfaces (the renderer passes surface coordinates in metres), so the
image motion they produce obeys the scene geometry: parallax is right by construction. Each
texture is a tileable grey-level detail map made by filtering white noise in the Fourier domain
(periodic by construction); materials tint it. Mip levels stop distant surfaces from aliasing
into flicker that no real camera would see.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def tileable_noise(rng: np.random.Generator, size: int, beta: float, low_cut: float = 1.0) -> np.ndarray:
    """Periodic noise with power spectrum ~ 1/f^beta, normalised to zero mean, unit std."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.rfftfreq(size)[None, :] * size
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    gain = np.where(f >= low_cut, f ** (-beta / 2.0), 0.0)
    out = np.fft.irfft2(np.fft.rfft2(white) * gain, s=(size, size))
    out -= out.mean()
    out /= out.std() + 1e-12
    return out


@dataclass
class MipTexture:
    """A square grey-level texture and its box-filtered pyramid, stored flat for gathers."""

    flat: np.ndarray  # all levels concatenated, float32
    offsets: np.ndarray  # start of each level in ``flat``
    sizes: np.ndarray  # side length of each level
    texels_per_metre: float

    @classmethod
    def from_image(cls, image: np.ndarray, texels_per_metre: float) -> MipTexture:
        levels = [np.asarray(image, dtype=np.float32)]
        while levels[-1].shape[0] > 4:
            a = levels[-1]
            levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
        sizes = np.array([lv.shape[0] for lv in levels], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes**2)[:-1]]).astype(np.int64)
        flat = np.concatenate([lv.ravel() for lv in levels]).astype(np.float32)
        return cls(flat=flat, offsets=offsets, sizes=sizes, texels_per_metre=texels_per_metre)

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Bilinear sample at surface coordinates (metres) with a pixel footprint (metres)."""
        texels = np.maximum(footprint * self.texels_per_metre, 1e-6)
        level = np.clip(np.floor(np.log2(texels) + 0.5), 0, len(self.sizes) - 1).astype(np.int64)
        scale = self.texels_per_metre / (2.0**level)
        size = self.sizes[level]
        x = u * scale - 0.5
        y = v * scale - 0.5
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0).astype(np.float32)
        fy = (y - y0).astype(np.float32)
        x0 = x0.astype(np.int64) % size
        y0 = y0.astype(np.int64) % size
        x1 = (x0 + 1) % size
        y1 = (y0 + 1) % size
        base = self.offsets[level]
        t = self.flat
        a = t[base + y0 * size + x0]
        b = t[base + y0 * size + x1]
        c = t[base + y1 * size + x0]
        d = t[base + y1 * size + x1]
        top = a + (b - a) * fx
        bottom = c + (d - c) * fx
        return top + (bottom - top) * fy


def make_texture_bank(rng: np.random.Generator, size: int = 256) -> dict[str, MipTexture]:
    """The detail maps that the materials use, drawn from one generator (deterministic)."""
    fine = tileable_noise(rng, size, beta=1.2)
    coarse = tileable_noise(rng, size, beta=3.0)
    blotch = tileable_noise(rng, size, beta=2.2)
    leaves = np.tanh(1.5 * tileable_noise(rng, size, beta=1.6))
    clouds = np.clip(tileable_noise(rng, size, beta=3.2) * 0.8 + 0.2, 0.0, None)
    return {
        # asphalt: grain at 2.5 cm plus patches of repair at metre scale
        "asphalt": MipTexture.from_image(0.55 * fine + 0.45 * coarse, texels_per_metre=24.0),
        "concrete": MipTexture.from_image(0.5 * fine + 0.5 * coarse, texels_per_metre=20.0),
        "grass": MipTexture.from_image(0.6 * blotch + 0.4 * fine, texels_per_metre=12.0),
        "plaster": MipTexture.from_image(0.6 * coarse + 0.4 * fine, texels_per_metre=16.0),
        "leaves": MipTexture.from_image(leaves, texels_per_metre=10.0),
        "paint": MipTexture.from_image(0.3 * fine + 0.7 * coarse, texels_per_metre=32.0),
        "clouds": MipTexture.from_image(clouds, texels_per_metre=1.0),
    }


def hash01(*ints: np.ndarray) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) from integer arrays (per-cell variation)."""
    h = np.uint64(1469598103934665603)
    acc = np.full(np.broadcast(*ints).shape, h, dtype=np.uint64)
    for k in ints:
        acc ^= np.asarray(k).astype(np.int64).astype(np.uint64)
        acc *= np.uint64(1099511628211)
        acc ^= acc >> np.uint64(29)
    return (acc % np.uint64(1 << 24)).astype(np.float32) / float(1 << 24)
