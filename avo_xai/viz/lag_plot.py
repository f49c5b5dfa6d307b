"""Memory by frame: the share of each lag with its interval, and the per-lag maps of a frame."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd


def _lag(statistic: str) -> int:
    return int(str(statistic).removeprefix("lag "))


def lag_profile(summary: pd.DataFrame, title: str = "Share of F(x) - F(baseline) by lag") -> plt.Figure:
    """``summary``: model, statistic ("lag K"), estimate, ci_low, ci_high; lag -1 is the state
    before the window, drawn at the left."""
    fig, ax = plt.subplots(figsize=(7.0, 3.0))
    models = list(dict.fromkeys(summary["model"]))
    width = 0.8 / max(len(models), 1)
    lags = sorted({_lag(s) for s in summary["statistic"]})
    for k, m in enumerate(models):
        g = summary[summary["model"] == m].assign(lag=lambda d: d["statistic"].map(_lag)).set_index("lag").reindex(lags)
        x = np.arange(len(lags)) + (k - (len(models) - 1) / 2) * width
        est = g["estimate"].to_numpy(float)
        err = np.vstack([est - g["ci_low"].to_numpy(float), g["ci_high"].to_numpy(float) - est])
        ax.bar(x, est, width, yerr=np.nan_to_num(err), capsize=2, label=m)
    ax.axhline(0.0, color="0.2", lw=0.6)
    ax.set_xticks(np.arange(len(lags)))
    ax.set_xticklabels(["state" if v < 0 else str(v) for v in lags], fontsize=7)
    ax.set_xlabel("lag (pairs back; state: before the window)", fontsize=8)
    ax.tick_params(axis="y", labelsize=7)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def lag_maps_figure(maps: dict[str, np.ndarray], title: str = "Attribution of each lag's pair") -> plt.Figure:
    """``maps``: label -> (lags, 6, H, W) attributions, lag 0 first; |A| summed over channels
    and both frames, one colour scale a row."""
    rows = list(maps.items())
    n = max(m.shape[0] for _, m in rows)
    fig, axes = plt.subplots(len(rows), n, figsize=(1.9 * n, 0.9 * len(rows) + 0.4), squeeze=False)
    for r, (label, m) in enumerate(rows):
        mag = np.abs(m).sum(1)
        vmax = float(np.percentile(mag, 99.5)) or 1.0
        for k in range(n):
            ax = axes[r, k]
            ax.axis("off")
            if k < len(mag):
                ax.imshow(mag[k], cmap="Reds", vmin=0, vmax=vmax)
                ax.set_title(f"{label}, lag {k}" if k == 0 else f"lag {k}", fontsize=6)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
