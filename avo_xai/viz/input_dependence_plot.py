"""Does the model look? The input-dependence ratios of each model with their intervals."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

_SHOWN = ("static_share", "black_share", "reversed_tz_ratio", "distant_state_change", "initial_state_change")


def input_dependence_figure(summary: pd.DataFrame, threshold: float) -> plt.Figure:
    """Grouped bars (one group a ratio, one bar a model) with their intervals; the flag's
    threshold dashed, -1 (the reversed pair read as the inverse motion) dotted."""
    stats = [s for s in _SHOWN if s in set(summary["statistic"])]
    models = list(dict.fromkeys(summary["model"]))
    fig, ax = plt.subplots(figsize=(1.4 + 1.5 * len(stats), 3.2))
    width = 0.8 / max(len(models), 1)
    for k, m in enumerate(models):
        g = summary[summary["model"] == m].set_index("statistic").reindex(stats)
        x = np.arange(len(stats)) + (k - (len(models) - 1) / 2) * width
        est = g["estimate"].to_numpy(float)
        err = np.vstack([est - g["ci_low"].to_numpy(float), g["ci_high"].to_numpy(float) - est])
        ax.bar(x, est, width, yerr=np.nan_to_num(err), capsize=2, label=m)
    ax.axhline(threshold, color="tab:red", ls="--", lw=0.8)
    ax.axhline(-1.0, color="0.4", ls=":", lw=0.8)
    ax.axhline(0.0, color="0.2", lw=0.6)
    ax.set_xticks(np.arange(len(stats)))
    ax.set_xticklabels([s.replace("_", " ") for s in stats], fontsize=7)
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(fontsize=7)
    ax.set_title("Does the model look? (state of the real sequence held)", fontsize=9)
    fig.tight_layout()
    return fig
