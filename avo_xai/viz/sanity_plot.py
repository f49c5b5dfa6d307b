"""Figures of the model-randomisation sanity check: similarity to the trained maps against the
cascade stage, and a strip of one frame's maps stage by stage. Inputs are plain tables and
arrays; nothing here runs models."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from avo_xai.errors import AvoXaiError
from avo_xai.viz.overlay import side_by_side
from avo_xai.viz.trajectories import model_colour

METRICS = {"spearman": "Spearman rank correlation", "ssim": "SSIM"}
_LINESTYLES = ["-", "--", ":", "-."]


def stage_order(table: pd.DataFrame) -> list[str]:
    """The stages of every (model, method) in one order, output to input: each model's own order,
    merged (a stage one model lacks, e.g. attention, sits where the models that have it put it)."""
    order: list[str] = []
    for _, g in table.groupby(["model", "method"], sort=False):
        last = -1
        for stage in dict.fromkeys(g["stage"]):
            if stage in order:
                last = order.index(stage)
            else:
                last += 1
                order.insert(last, stage)
    return order


def sanity_figure(table: pd.DataFrame, title: str = "") -> Figure:
    """Spearman and SSIM against the cascade stage, one line per model and method.

    ``table`` has the columns of :meth:`avo_xai.trust.sanity.SanityResult.to_frame` (model,
    method, metric, stage, value; several results concatenated). Stage k on the x axis is the
    model with every stage from the head through k re-initialised."""
    missing = {"model", "method", "metric", "stage", "value"} - set(table.columns)
    if missing:
        raise AvoXaiError(f"table lacks the columns {sorted(missing)}; pass SanityResult.to_frame() rows")
    order = stage_order(table)
    x = {s: k for k, s in enumerate(order)}
    methods = list(dict.fromkeys(table["method"]))
    models = list(dict.fromkeys(table["model"]))
    fig, axes = plt.subplots(1, 2, figsize=(min(14.0, max(8.0, 0.9 * len(order))), 3.6), sharex=True)
    for ax, (metric, label) in zip(axes, METRICS.items()):
        for (model, method), g in table[table["metric"] == metric].groupby(["model", "method"], sort=False):
            ax.plot([x[s] for s in g["stage"]], g["value"], marker="o", ms=3.5, lw=1.4,
                    color=model_colour(model, models.index(model)),
                    ls=_LINESTYLES[methods.index(method) % len(_LINESTYLES)], label=f"{model} / {method}")
        ax.axhline(0.0, color="#888888", lw=0.8)
        ax.set_ylim(-0.2, 1.05)
        ax.set_ylabel(label)
        ax.set_xticks(range(len(order)))
        ax.set_xticklabels(order, rotation=60, ha="right", fontsize=8)
        ax.set_xlabel("re-initialised from the head through")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower left")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def colour_map(saliency: np.ndarray, size: tuple[int, int] | None = None) -> np.ndarray:
    """An (H, W) map min-max scaled and coloured with OpenCV's inferno, RGB uint8, optionally
    resized to ``size`` (H, W)."""
    m = np.asarray(saliency, np.float32)
    span = float(np.ptp(m))
    u8 = np.zeros(m.shape, np.uint8) if span == 0 else ((m - m.min()) / span * 255).astype(np.uint8)
    if size is not None and u8.shape != tuple(size):
        u8 = cv2.resize(u8, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
    return cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def stage_tiles(trained: np.ndarray, stage_maps: Sequence[np.ndarray], stages: Sequence[str], frame: int = 0,
                show: Sequence[int] | None = None, size: tuple[int, int] | None = None) -> np.ndarray:
    """One frame's maps in a row, RGB uint8: the trained model's, then those of the stages
    ``show`` (indices; default all), each scaled to its own range (the pattern, not the size,
    is what the check compares). ``trained`` (N, H, W) and ``stage_maps`` (one (N, H, W) per
    stage) as :class:`~avo_xai.trust.sanity.SanityResult` keeps them."""
    if len(stage_maps) != len(stages):
        raise AvoXaiError(f"{len(stage_maps)} stage maps for {len(stages)} stage names; pass one name per stage")
    if not 0 <= frame < len(trained):
        raise AvoXaiError(f"frame {frame} is out of range for {len(trained)} maps; use 0..{len(trained) - 1}")
    show = range(len(stages)) if show is None else show
    panels = [("trained", colour_map(trained[frame], size))]
    panels += [(f"-> {stages[k]}", colour_map(stage_maps[k][frame], size)) for k in show]
    return side_by_side(panels)
