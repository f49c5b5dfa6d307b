"""Deletion and insertion curves of saliency maps: one row per set of curves (a frame, a model or
a method), a deletion and an insertion panel each. Reads finished curves; runs no model."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np
from matplotlib.figure import Figure


class FaithfulnessCurves(Protocol):
    """What the figure reads of a set of curves (:class:`avo_xai.trust.curves.FaithfulnessCurves`)."""

    frame: int
    fractions: np.ndarray
    curves: Mapping[tuple[str, str, str], np.ndarray]

ORDER_COLOURS = {"morf": "#c0392b", "lerf": "#2166ac", "random": "#7f7f7f"}
REPLACEMENT_STYLES = {"plain": "-", "road": "--"}


def _labelled(curves) -> list[tuple[str, FaithfulnessCurves]]:
    if isinstance(curves, Mapping):
        return [(str(k), v) for k, v in curves.items()]
    if not isinstance(curves, Sequence):
        curves = [curves]
    return [(f"frame {c.frame}", c) for c in curves]


def _draw_panel(ax, curves: FaithfulnessCurves, kind: str, normalised: bool) -> None:
    x = 100 * np.asarray(curves.fractions)
    for k, order, replacement in curves.curves:
        if k != kind:
            continue
        y = curves.normalised(kind, order, replacement) if normalised else curves.curve(kind, order, replacement)
        colour = ORDER_COLOURS.get(order, "k")
        ax.plot(x, y, color=colour, ls=REPLACEMENT_STYLES.get(replacement, ":"), lw=1.4,
                label=f"{order} {replacement} (AUC {curves.auc(kind, order, replacement):.2f})")
        std = curves.random_std.get((kind, order, replacement))
        if std is not None and replacement == "plain":
            scale = abs(curves.f_input - curves.f_baseline) if normalised else 1.0
            s = std / scale if scale > 0 else np.full_like(std, np.nan)
            ax.fill_between(x, y - s, y + s, color=colour, alpha=0.15, lw=0)
    if not normalised:
        ax.axhline(curves.f_input, color="k", lw=0.6, ls=":")
        ax.axhline(curves.f_baseline, color="k", lw=0.6, ls="-.")


def faithfulness_figure(curves: FaithfulnessCurves | Sequence[FaithfulnessCurves] | Mapping[str, FaithfulnessCurves],
                        normalised: bool = True, title: str = "", width_in: float = 8.0) -> Figure:
    """Deletion (left) and insertion (right) curves of one or several curve sets, one row each
    (a mapping's keys label the rows, else the frame does): colour by order (morf red, lerf blue,
    random grey with its spread over permutations), plain replacement solid, ROAD dashed; the
    legend gives each curve's normalised AUC. ``normalised=False`` draws raw F with F(x) dotted
    and F(baseline) dash-dotted."""
    rows = _labelled(curves)
    if not rows:
        raise ValueError("faithfulness_figure needs at least one set of curves")
    fig = Figure(figsize=(width_in, 2.6 * len(rows) + 0.4))
    axes = fig.subplots(len(rows), 2, squeeze=False, sharex=True)
    for (label, c), pair in zip(rows, axes):
        for ax, kind in zip(pair, ("deletion", "insertion")):
            _draw_panel(ax, c, kind, normalised)
            ax.set_title(f"{label}: {kind}", fontsize=9)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, loc="best")
        pair[0].set_ylabel("(F - F(b)) / (F(x) - F(b))" if normalised else "F")
    for ax in axes[-1]:
        ax.set_xlabel("patches changed [%]")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
