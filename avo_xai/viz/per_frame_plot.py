"""The small plot a report shows above a per-frame table: every numeric column of the table over
frames, one small panel a column and one line a model (and edit, method, ...), so that the table
below it can stay folded until a number is wanted."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from avo_xai.viz.trajectories import model_colour

#: the most panels drawn (the first columns of a wider table); the table keeps them all
MAX_PANELS = 12
#: panels a row
PANELS_A_ROW = 4


def plotted_columns(df: pd.DataFrame, frame: str = "frame") -> list[str]:
    """The columns the plot draws: numeric (not yes/no) ones other than ``frame`` with a finite
    value, in table order."""
    out = []
    for c in df.columns:
        if c == frame or pd.api.types.is_bool_dtype(df[c]) or not pd.api.types.is_numeric_dtype(df[c]):
            continue
        if np.isfinite(pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=float)).any():
            out.append(c)
    return out


def group_columns(df: pd.DataFrame, frame: str = "frame") -> list[str]:
    """The columns whose values tell the lines apart: the text ones (model, edit, method, ...)."""
    return [c for c in df.columns if c != frame and not pd.api.types.is_numeric_dtype(df[c])
            and not pd.api.types.is_bool_dtype(df[c])]


def per_frame_plot(df: pd.DataFrame, frame: str = "frame") -> Figure | None:
    """Small panels of each numeric column of ``df`` against ``frame`` (at most
    :data:`MAX_PANELS`), a line for each combination of its text columns that differ; None when
    the table has no frames or nothing numeric to draw."""
    if frame not in df.columns or not len(df):
        return None
    columns = plotted_columns(df, frame)[:MAX_PANELS]
    if not columns:
        return None
    keys = [c for c in group_columns(df, frame) if df[c].nunique(dropna=False) > 1]
    groups = list(df.groupby(keys, sort=False, dropna=False)) if keys else [((), df)]
    ncols = min(PANELS_A_ROW, len(columns))
    nrows = math.ceil(len(columns) / ncols)
    width, height = 2.6 * ncols, 1.35 * nrows + 0.6  # inches
    fig, axes = plt.subplots(nrows, ncols, figsize=(width, height), sharex=True, squeeze=False)
    few = df[frame].nunique() < 3  # a line needs points to be seen
    for k, (key, g) in enumerate(groups):
        key = key if isinstance(key, tuple) else (key,)
        label = ", ".join(str(v) for v in key) or None
        colour = model_colour(str(key[0]), k) if keys == ["model"] else f"C{k % 10}"
        g = g.sort_values(frame, kind="stable")
        for ax, c in zip(axes.flat, columns):
            ax.plot(g[frame], g[c], color=colour, lw=1.0, marker="o" if few else None, ms=3, label=label)
    for i, ax in enumerate(axes.flat):
        if i >= len(columns):  # an empty slot of the last row: the panel above it shows the frames
            ax.set_visible(False)
            axes.flat[i - ncols].xaxis.set_tick_params(labelbottom=True)
            axes.flat[i - ncols].set_xlabel(frame, fontsize=7)
            continue
        ax.set_title(str(columns[i]), fontsize=8, loc="left")
        ax.tick_params(labelsize=7)
        ax.yaxis.get_offset_text().set_fontsize(6)
        ax.grid(alpha=0.25)
        if i >= len(columns) - ncols:
            ax.set_xlabel(frame, fontsize=7)
    # margins in inches, so that the tick labels fit whatever the number of panels; no tight
    # layout (it draws the figure once more)
    top = 1 - (0.55 if keys else 0.3) / height  # room for the titles, and the legend above them
    fig.subplots_adjust(left=0.55 / width, right=1 - 0.1 / width, bottom=0.5 / height, top=top, wspace=0.35,
                        hspace=0.5)
    if keys:
        handles, labels = axes.flat[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper left", ncol=min(len(labels), 4), fontsize=7, frameon=False,
                   bbox_to_anchor=(0.0, 1.0))
    return fig


__all__ = ["MAX_PANELS", "group_columns", "per_frame_plot", "plotted_columns"]
