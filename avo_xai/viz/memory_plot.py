"""The memory-attribution timeline: per model and frame, the share of F(x) - F(baseline) that came
from the current pair and the share from the recurrent state, and optionally the output with and
without memory. Input is the table of :meth:`avo_xai.attribution.memory.MemoryResult.table`
(several models concatenated); nothing here runs models."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pandas as pd
from matplotlib.figure import Figure

from avo_xai.errors import AvoXaiError
from avo_xai.viz.trajectories import model_colour

PAIR_COLOUR, MEMORY_COLOUR = "#2a7fbf", "#e0782b"
_SHARE_COLUMNS = ("model", "frame", "pair_share", "memory_share")
_OUTPUT_COLUMNS = ("f_input", "f_memoryless")


def memory_timeline(table: pd.DataFrame, outputs: bool = True, unit: str = "", title: str = "") -> Figure:
    """One share panel per model (pair and memory share per frame, lines: shares are signed and
    need not lie in [0, 1]); with ``outputs`` a last panel of F(x, s) (solid) and F(x, s_b), the
    output without memory (dashed), for every model. ``unit`` labels that panel's axis."""
    missing = [c for c in _SHARE_COLUMNS + (_OUTPUT_COLUMNS if outputs else ()) if c not in table.columns]
    if missing:
        raise AvoXaiError(f"the memory table lacks the columns {', '.join(missing)}; pass MemoryResult.table()")
    if table.empty:
        raise AvoXaiError("the memory table has no rows; explain at least one frame first")
    models = list(dict.fromkeys(table["model"]))
    rows = len(models) + int(outputs)
    fig, axes = plt.subplots(rows, 1, figsize=(8.0, 1.9 * rows + 0.6), sharex=True, squeeze=False)
    for ax, model in zip(axes[:, 0], models):
        g = table[table["model"] == model].sort_values("frame")
        ax.axhline(0.0, color="0.6", lw=0.7)
        ax.axhline(1.0, color="0.6", lw=0.7, ls=":")
        ax.plot(g["frame"], g["pair_share"], color=PAIR_COLOUR, marker=".", lw=1.4, label="pair (t-1, t)")
        ax.plot(g["frame"], g["memory_share"], color=MEMORY_COLOUR, marker=".", lw=1.4, label="memory (state)")
        ax.set_ylabel(f"{model}\nshare")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    if outputs:
        ax = axes[-1, 0]
        for k, model in enumerate(models):
            g = table[table["model"] == model].sort_values("frame")
            colour = model_colour(model, k)
            ax.plot(g["frame"], g["f_input"], color=colour, lw=1.4, label=f"{model} F(x, s)")
            ax.plot(g["frame"], g["f_memoryless"], color=colour, lw=1.2, ls="--", label=f"{model} F(x, s_b)")
        ax.set_ylabel(f"output [{unit}]" if unit else "output")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=max(1, len(models)))
    axes[-1, 0].set_xlabel("frame")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
