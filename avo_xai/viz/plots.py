"""Matplotlib figures of the analyses: loss traces with the moving-object area, and salient-
category timelines in the Cityscapes palette. Inputs are plain tables; nothing here runs models."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.patches import Patch

from avo_xai.viz.trajectories import model_colour


def loss_figure(table: pd.DataFrame, moving_area: pd.Series | None = None, title: str = "",
                moving_label: str = "moving-object area"):
    """Frame-to-frame loss per model (log scale) with the moving-object area on a twin axis."""
    fig, ax = plt.subplots(figsize=(8.0, 3.4))
    for k, (model, g) in enumerate(table.groupby("model", sort=False)):
        ax.plot(g["frame"], g["loss"], color=model_colour(model, k), lw=1.4, label=model)
    ax.set_yscale("log")
    ax.set_xlabel("frame")
    ax.set_ylabel("frame-to-frame loss")
    ax.grid(alpha=0.3, which="both")
    handles, labels = ax.get_legend_handles_labels()
    if moving_area is not None and len(moving_area):
        ax2 = ax.twinx()
        ax2.fill_between(moving_area.index, 0, 100 * moving_area.to_numpy(), color="#f0a030", alpha=0.25, step="mid")
        ax2.set_ylabel(f"{moving_label} [%]", color="#b07010")
        ax2.set_ylim(0, max(5.0, 110 * float(moving_area.max())))
        handles.append(Patch(color="#f0a030", alpha=0.35))
        labels.append(moving_label)
    ax.legend(handles, labels, loc="upper left", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


def timeline_figure(top: pd.DataFrame, colors: dict[str, tuple[int, int, int]], title: str = ""):
    """One strip per model: the top salient category of each frame in its palette colour."""
    models = list(dict.fromkeys(top["model"]))
    fig, axes = plt.subplots(len(models), 1, figsize=(8.0, 0.75 * len(models) + 1.1), squeeze=False)
    used = []
    for ax, model in zip(axes[:, 0], models):
        g = top[top["model"] == model].sort_values("frame")
        frames = g["frame"].to_numpy()
        rgb = np.array([[colors[c] for c in g["category"]]], dtype=float) / 255.0
        ax.imshow(rgb, aspect="auto", interpolation="nearest",
                  extent=(frames[0] - 0.5, frames[-1] + 0.5, 0, 1))
        ax.set_yticks([])
        ax.set_ylabel(model, rotation=0, ha="right", va="center")
        used = list(dict.fromkeys([*used, *g["category"]]))  # one legend entry per category
    axes[-1, 0].set_xlabel("frame")
    handles = [Patch(color=np.array(colors[c]) / 255.0, label=c) for c in used]
    ncol = min(6, len(handles))
    rows = -(-len(handles) // ncol)
    fig.set_figheight(fig.get_figheight() + 0.22 * rows)
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 0.0))
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.22 * rows / fig.get_figheight() + 0.04, 1, 1))
    return fig


def image_sheet(images: list[tuple[str, np.ndarray]], columns: int = 1, width_in: float = 7.0):
    """Images (RGB) with captions on one figure (saliency panels for a paper)."""
    rows = int(np.ceil(len(images) / columns))
    h, w = images[0][1].shape[:2]
    fig, axes = plt.subplots(rows, columns, figsize=(width_in, width_in * rows * h / (w * columns) + 0.3 * rows),
                             squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (caption, img) in zip(axes.ravel(), images):
        ax.imshow(img)
        ax.set_title(caption, fontsize=8)
    fig.tight_layout()
    return fig
