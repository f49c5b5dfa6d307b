"""Figures of the agreement between attribution mass and causal effect: the methods ranked with
their intervals (a forest plot), and each method's mass against each object's effect."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from avo_xai.viz.forest_plot import forest_plot


def agreement_forest(agreement: pd.DataFrame, differences: pd.DataFrame, title: str = "") -> plt.Figure:
    """Spearman's rho of every model and method with its interval, best first, and the paired
    differences between methods."""
    rows = [{"check": r.model, "statistic": "spearman", "model": r.method, "estimate": r.spearman,
             "ci_low": r.spearman_lo, "ci_high": r.spearman_hi, "kind": "interval"}
            for r in agreement.sort_values(["model", "spearman"], ascending=[True, False]).itertuples()]
    rows += [{"check": r.model, "statistic": "spearman", "model": f"{r.method_a} - {r.method_b}",
              "estimate": r.difference, "ci_low": r.low, "ci_high": r.high, "kind": "difference"}
             for r in differences.itertuples()]
    return forest_plot(pd.DataFrame(rows), title=title or "rank agreement of |mass| with |effect| per object")


def mass_effect_scatter(objects: pd.DataFrame) -> plt.Figure:
    """One panel per model and method: each object's |mass| against the |effect| of removing it."""
    models, methods = list(dict.fromkeys(objects.model)), list(dict.fromkeys(objects.method))
    fig, axes = plt.subplots(len(models), len(methods), figsize=(2.6 * len(methods) + 0.6, 2.4 * len(models) + 0.4),
                             squeeze=False)
    for i, model in enumerate(models):
        for j, method in enumerate(methods):
            ax = axes[i, j]
            g = objects[(objects.model == model) & (objects.method == method)]
            x, y = g.effect.abs().to_numpy(float), g.mass_abs.to_numpy(float)
            keep = (x > 0) & (y > 0)
            ax.scatter(x[keep], y[keep], s=6, alpha=0.6, color="tab:blue")
            if keep.any():
                ax.set_xscale("log")
                ax.set_yscale("log")
            ax.set_title(f"{model}, {method}", fontsize=8)
            ax.tick_params(labelsize=6)
            if i == len(models) - 1:
                ax.set_xlabel("|effect| of removing the object", fontsize=7)
            if j == 0:
                ax.set_ylabel("|mass| on the object", fontsize=7)
            ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def class_timeline_plot(timeline: pd.DataFrame) -> plt.Figure:
    """Per model and method, the salient class of each frame (the most mass) above the causal
    one (the largest effect of removing the class)."""
    keys = list(dict.fromkeys(zip(timeline.model, timeline.method)))
    classes = sorted(set(timeline.salient_class.dropna()) | set(timeline.causal_class.dropna()))
    colour = {c: plt.cm.tab10(k % 10) for k, c in enumerate(classes)}
    fig, axes = plt.subplots(len(keys), 1, figsize=(8.0, 0.9 * len(keys) + 0.8), squeeze=False)
    for ax, (model, method) in zip(axes[:, 0], keys):
        g = timeline[(timeline.model == model) & (timeline.method == method)]
        for y, column in ((1, "salient_class"), (0, "causal_class")):
            ax.scatter(g.frame, np.full(len(g), y), c=[colour.get(c, (0.7, 0.7, 0.7, 1)) for c in g[column]],
                       marker="s", s=18)
        ax.set_yticks([0, 1])
        ax.set_yticklabels(["causal", "salient"], fontsize=7)
        ax.set_ylim(-0.6, 1.6)
        ax.set_title(f"{model}, {method}: salient and causal class per frame", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
    handles = [plt.Line2D([], [], marker="s", ls="", color=colour[c], label=c) for c in classes]
    if handles:
        axes[0, 0].legend(handles=handles, fontsize=6, ncol=min(len(handles), 6), loc="upper center",
                          bbox_to_anchor=(0.5, 1.9), frameon=False)
    fig.tight_layout()
    return fig
