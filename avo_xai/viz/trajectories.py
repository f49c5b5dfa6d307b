"""Trajectory plots in the x-z plane (KITTI's bird's-eye view), ground truth against estimates."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

MODEL_COLOURS = {"avo": "#d62728", "deepvo": "#1f77b4", "zero-motion": "#999999"}
_FALLBACK = ["#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"]


def model_colour(name: str, index: int = 0) -> str:
    return MODEL_COLOURS.get(name, _FALLBACK[index % len(_FALLBACK)])


def plot_trajectories(gt: np.ndarray | None, estimates: dict[str, np.ndarray], title: str = ""):
    """x-z plot of (N, 4, 4) poses; returns the matplotlib figure."""
    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    if gt is not None:
        ax.plot(gt[:, 0, 3], gt[:, 2, 3], color="black", lw=1.8, label="ground truth")
        ax.plot(gt[0, 0, 3], gt[0, 2, 3], "ko", ms=5)
    for k, (name, poses) in enumerate(estimates.items()):
        ax.plot(poses[:, 0, 3], poses[:, 2, 3], color=model_colour(name, k), lw=1.3, label=name)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    return fig
