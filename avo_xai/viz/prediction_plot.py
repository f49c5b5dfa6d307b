"""The per-frame error timeline: each model's estimated speed against the ground truth, its speed
and yaw-rate errors, and optionally a per-frame attribution statistic on the same frame axis,
so that a change in the maps can be read against a change in the error."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from avo_xai.viz.trajectories import model_colour

#: the attribution statistics picked, in this order, when ``stats`` holds several columns
PREFERRED_STATS = ("moving_share", "completeness", "covered_share")


def _stat_column(stats: pd.DataFrame, stat: str | None) -> str:
    if stat is not None:
        if stat not in stats.columns:
            raise ValueError(f"stats has no column {stat!r} (columns: {', '.join(map(str, stats.columns))})")
        return stat
    numeric = [c for c in stats.columns if c not in ("model", "frame") and pd.api.types.is_numeric_dtype(stats[c])]
    if len(numeric) == 1:
        return numeric[0]
    for c in PREFERRED_STATS:
        if c in numeric:
            return c
    raise ValueError("stats holds several numeric columns; name the one to plot with stat=")


def error_timeline(table: pd.DataFrame, stats: pd.DataFrame | None = None, stat: str | None = None,
                   marks: Sequence[int] = (), title: str = "") -> Figure:
    """Panels over frames: estimated vs true speed (m a frame), speed error, yaw-rate error
    (estimate minus truth) per model, and with ``stats`` (columns frame, optional model, and
    ``stat``: e.g. a completeness or moving-share table) that statistic in a last panel.
    ``marks``: frames to draw as vertical lines (e.g. the frames shown as panels)."""
    has_gt = bool(table["gt_speed_m"].notna().any())
    n = 3 + (stats is not None)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.9 * n + 0.4), sharex=True, squeeze=False)
    axes = axes[:, 0]
    models = list(dict.fromkeys(table["model"]))
    for k, model in enumerate(models):
        g = table[table["model"] == model].sort_values("frame")
        c = model_colour(model, k)
        axes[0].plot(g["frame"], g["est_speed_m"], color=c, lw=1.2, label=f"{model} estimate")
        axes[1].plot(g["frame"], g["speed_error_m"], color=c, lw=1.2, label=model)
        axes[2].plot(g["frame"], g["yaw_error_deg"], color=c, lw=1.2, label=model)
    if has_gt:
        gt = table.drop_duplicates("frame").sort_values("frame")
        axes[0].plot(gt["frame"], gt["gt_speed_m"], color="black", lw=1.4, ls="--", label="ground truth")
        for ax in axes[1:3]:
            ax.axhline(0.0, color="0.6", lw=0.8)
    else:
        for ax in axes[1:3]:
            ax.text(0.5, 0.5, "no ground truth: errors unknown", transform=ax.transAxes, ha="center",
                    va="center", color="0.4")
    axes[0].set_ylabel("speed (m/frame)")
    axes[1].set_ylabel("speed error (m)")
    axes[2].set_ylabel("yaw-rate error (deg)")
    # above the first panel, so that it hides no line
    axes[0].legend(fontsize=7, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=len(models) + 1, frameon=False,
                   borderaxespad=0.2)
    if stats is not None:
        col = _stat_column(stats, stat)
        ax = axes[3]
        groups = stats.groupby("model", sort=False) if "model" in stats.columns else [("", stats)]
        for k, (model, g) in enumerate(groups):
            g = g.sort_values("frame")
            ax.plot(g["frame"], g[col], color=model_colour(model, k) if model else "C0", lw=1.2,
                    label=model or col)
        ax.set_ylabel(col.replace("_", " "))
        if "model" in stats.columns:
            ax.legend(fontsize=7, loc="upper left", frameon=False)
    for ax in axes:
        for t in marks:
            ax.axvline(t, color="0.75", lw=0.8, ls=":")
        ax.grid(alpha=0.25)
    axes[-1].set_xlabel("frame")
    if title:
        axes[0].set_title(title, loc="left", fontsize=9)
    fig.tight_layout()
    return fig


def speed_bars(summary: pd.DataFrame) -> Figure:
    """Mean estimated against mean true speed per model (from
    :func:`~avo_xai.evaluation.prediction.prediction_summary`)."""
    fig, ax = plt.subplots(figsize=(4.5, 2.6))
    x = np.arange(len(summary))
    ax.bar(x - 0.2, summary["mean_est_speed_m"], 0.4, label="estimate")
    ax.bar(x + 0.2, summary["mean_gt_speed_m"].fillna(0.0), 0.4, color="0.3", label="ground truth")
    ax.set_xticks(x, summary["model"])
    ax.set_ylabel("mean speed (m/frame)")
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


__all__ = ["PREFERRED_STATS", "error_timeline", "speed_bars"]
