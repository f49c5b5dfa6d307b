"""Smooth random signals for the world's motion (lane keeping, speeds, exposure)."""

from __future__ import annotations

import numpy as np

_REACH = 4  # kernels reach 4 sigma: a shorter cut leaves a step that shows up as jitter


def _gaussian(sigma: float) -> np.ndarray:
    k = max(1, int(round(sigma)))
    x = np.arange(-_REACH * k, _REACH * k + 1) / k
    g = np.exp(-0.5 * x**2)
    return g / g.sum()


def smooth_noise(rng: np.random.Generator, n: int, scale: float, amplitude: float) -> np.ndarray:
    """Gaussian-filtered white noise: correlation length ``scale`` samples, std ``amplitude``."""
    kernel = _gaussian(scale)
    raw = rng.standard_normal(n + len(kernel) - 1)
    out = np.convolve(raw, kernel, mode="valid")
    # the filter's own gain, not the sample std: short sequences must not be blown up
    return out / np.sqrt(np.sum(kernel**2)) * amplitude


def lowpass(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian low-pass of a signal, edges held (same length as ``x``)."""
    kernel = _gaussian(sigma)
    pad = len(kernel) // 2
    return np.convolve(np.pad(x, pad, mode="edge"), kernel, mode="valid")
