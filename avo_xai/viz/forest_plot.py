"""A forest plot: each row an estimate with its interval, the paired differences between models
beside a line at zero (an interval that holds it is no significant difference). A row without
an interval (too few frames) is its estimate alone, a grey point without a bar, and its label
says why."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from avo_xai.stats.bootstrap import TOO_FEW_FRAMES, row_note


def _short(note: str) -> str:
    """A tick label's reason: "too few frames" rather than the whole note."""
    return "too few frames" if note == TOO_FEW_FRAMES else "no interval"


def forest_plot(intervals: pd.DataFrame, title: str = "") -> plt.Figure:
    """``intervals``: columns check, statistic, model, estimate, ci_low, ci_high, kind
    ("interval" or "difference"), and optionally note; one row of the plot each, grouped by
    kind."""
    groups = [(k, g) for k, g in intervals.groupby("kind", sort=False)]
    heights = [max(len(g), 1) for _, g in groups]
    fig, axes = plt.subplots(len(groups), 1, figsize=(8.0, 0.9 + 0.28 * sum(heights)), squeeze=False,
                             gridspec_kw={"height_ratios": heights})
    for ax, (kind, g) in zip(axes[:, 0], groups):
        y = np.arange(len(g))[::-1]
        est = g["estimate"].to_numpy(float)
        lo, hi = g["ci_low"].to_numpy(float), g["ci_high"].to_numpy(float)
        known = np.isfinite(lo) & np.isfinite(hi)
        colour = "tab:orange" if kind == "difference" else "tab:blue"
        ax.errorbar(est[known], y[known], xerr=[est[known] - lo[known], hi[known] - est[known]], fmt="o",
                    color=colour, ms=4, capsize=2)
        ax.plot(est[~known], y[~known], "o", color="0.6", ms=4)
        if kind == "difference":
            ax.axvline(0.0, color="0.3", lw=0.8, ls="--")
        ax.set_yticks(y)
        ax.set_yticklabels([f"{r['check']}: {r['statistic']}, {r['model']}"
                            + ("" if ok else f" ({_short(row_note(r))})") for ok, (_, r) in zip(known, g.iterrows())],
                           fontsize=7)
        ax.set_title("paired differences (first - second)" if kind == "difference" else "estimates", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
