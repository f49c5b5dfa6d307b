"""The scenario sheet, laid out like the paper's attribution figure: one column per scenario, the
frame on top and one overlay row per model below it, each panel titled with its scenario, frame
and the model's error. Inputs are plain images and strings; nothing here runs models."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

COLUMN_INCHES = 3.1


@dataclass
class SheetColumn:
    """One scenario: its title, frame and RGB image, each model's overlay and caption; a
    scenario that was not found has ``image=None`` and the reason in ``note``."""

    title: str
    frame: int | None
    image: np.ndarray | None
    overlays: dict[str, np.ndarray] = field(default_factory=dict)
    captions: dict[str, str] = field(default_factory=dict)
    note: str = ""


def _caption_lines(caption: str) -> str:
    """``est ... | gt ... | err ...`` on two lines: the error first, then estimate and truth."""
    parts = [p.strip() for p in caption.split("|")]
    err = [p for p in parts if p.startswith("err")]
    rest = [p for p in parts if not p.startswith("err")]
    return "\n".join(filter(None, [" | ".join(err), " | ".join(rest)]))


def scenario_sheet(columns: Sequence[SheetColumn], models: Sequence[str], title: str = "") -> Figure:
    """The sheet as a matplotlib figure (save it at 300 dpi for a paper)."""
    if not columns:
        raise ValueError("a scenario sheet needs at least one column")
    shapes = [c.image.shape[:2] for c in columns if c.image is not None]
    h, w = shapes[0] if shapes else (1, 3)
    rows = 1 + len(models)
    panel_h = COLUMN_INCHES * h / w
    fig, axes = plt.subplots(rows, len(columns), squeeze=False,
                             figsize=(COLUMN_INCHES * len(columns), rows * (panel_h + 0.5) + (0.35 if title else 0)))
    for j, col in enumerate(columns):
        top = axes[0, j]
        if col.image is None:
            top.set_facecolor("0.95")
            top.text(0.5, 0.5, "not found:\n" + textwrap.fill(col.note, 46), transform=top.transAxes, ha="center",
                     va="center", fontsize=5.5, color="0.3")
            top.set_title(col.title, fontsize=8, fontweight="bold")
            top.set_box_aspect(h / w)
        else:
            top.imshow(col.image)
            top.set_title(f"{col.title}\nframe {col.frame}", fontsize=8, fontweight="bold")
        for i, model in enumerate(models, start=1):
            ax = axes[i, j]
            if col.image is None or model not in col.overlays:
                ax.set_box_aspect(h / w)
                ax.set_facecolor("white")
            else:
                ax.imshow(col.overlays[model])
                caption = _caption_lines(col.captions.get(model, ""))
                ax.set_title(f"{model}, frame {col.frame}\n{caption}", fontsize=5.5)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig


__all__ = ["SheetColumn", "scenario_sheet"]
