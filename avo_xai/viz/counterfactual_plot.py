"""The effect timeline of a counterfactual: per frame, how far each model's estimate moves when
the pair is edited, how its error changes, and the area of the objects the edit concerns."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from avo_xai.viz.trajectories import model_colour

_STYLES = ("-", "--", ":", "-.")


def effect_timeline(effects: pd.DataFrame, title: str = "") -> Figure:
    """Panels over frames: ``delta_trans_m`` per model and edit, ``trans_error_change_m`` (where
    there is ground truth), and the moving-object area and the area each edit changed."""
    has_gt = bool(effects["trans_error_change_m"].notna().any())
    n = 2 + has_gt
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.9 * n + 0.4), sharex=True, squeeze=False)
    axes = axes[:, 0]
    edits = list(dict.fromkeys(effects["edit"]))
    models = list(dict.fromkeys(effects["model"]))
    several = len(edits) > 1
    for (edit, model), g in effects.groupby(["edit", "model"], sort=False):
        g = g.sort_values("frame")
        style = dict(color=model_colour(model, models.index(model)), lw=1.2,
                     ls=_STYLES[edits.index(edit) % len(_STYLES)], label=f"{model}, {edit}" if several else model)
        axes[0].plot(g["frame"], g["delta_trans_m"], **style)
        if has_gt:
            axes[1].plot(g["frame"], g["trans_error_change_m"], **style)
    axes[0].set_ylabel("change of the\ntranslation (m)")
    # above the first panel, left-aligned: the title goes above the legend (fig.suptitle)
    axes[0].legend(fontsize=7, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4, frameon=False,
                   borderaxespad=0.2)
    if has_gt:
        axes[1].axhline(0.0, color="0.6", lw=0.8)
        axes[1].set_ylabel("change of the\ntranslation error (m)")
    ax = axes[-1]
    area = effects.drop_duplicates("frame").sort_values("frame")
    if area["moving_area"].notna().any():
        ax.fill_between(area["frame"], 0, 100 * area["moving_area"], color="tab:red", alpha=0.25,
                        label="moving objects")
    for k, edit in enumerate(edits):
        g = effects[effects["edit"] == edit].drop_duplicates("frame").sort_values("frame")
        ax.plot(g["frame"], 100 * g["edited_area"], color="tab:purple", lw=1.2, ls=_STYLES[k % len(_STYLES)],
                label=f"pixels {edit} changed")
    ax.set_ylabel("area of the pair (%)")
    ax.legend(fontsize=7, loc="upper left", frameon=False)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for a in axes:
        a.grid(alpha=0.25)
    axes[-1].set_xlabel("frame")
    if title:
        fig.suptitle(title, x=0.01, ha="left", fontsize=9)
    fig.tight_layout()
    return fig
