"""Moving-object share: how much attribution mass falls on moving objects, against the area
they cover. Ground truth on the built-in data (its dynamic masks); on KITTI the potentially
moving classes (vehicles and people) of user segmentation masks stand in for it.

This is how the toolkit tests the paper's claim that attention rejects moving objects; the
numbers are reported whichever way they fall.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from avo_xai.stats.bootstrap import FrameStatistic, frame_differences, model_intervals, ratio_of_means
from avo_xai.attribution.result import AttributionResult

MaskFn = Callable[[int, tuple[int, int]], np.ndarray]  # (frame, size) -> bool mask


def moving_share(result: AttributionResult, moving: MaskFn) -> pd.DataFrame:
    """Per frame: attribution share on moving pixels (both frames of the pair, each with its own
    mask), their area share, and the ratio of the two."""
    rows = []
    size = tuple(result.input_size)
    for fa in result.frames:
        prev, cur = np.abs(fa.prev).sum(0), np.abs(fa.cur).sum(0)
        m_prev, m_cur = moving(fa.frame - 1, size), moving(fa.frame, size)
        total = prev.sum() + cur.sum()
        on = prev[m_prev].sum() + cur[m_cur].sum()
        area = 0.5 * (m_prev.mean() + m_cur.mean())
        share = float(on / total) if total > 0 else 0.0
        rows.append({"model": result.model, "frame": fa.frame, "moving_share": share,
                     "moving_area": float(area), "ratio": share / area if area > 0 else np.nan})
    return pd.DataFrame(rows)


def share_to_area_ratio(share: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Batched (resamples x frames) mean share over mean area, both over the frames with moving
    objects in view (frames without them have area 0 and drop out of both sums)."""
    return ratio_of_means(np.where(area > 0, share, 0.0), area)


#: the statistic behind ``share_to_area_ratio``, for intervals and paired differences
RATIO = {"share_to_area_ratio": FrameStatistic(("moving_share", "moving_area"), share_to_area_ratio,
                                              over="moving_area")}


def moving_summary(table: pd.DataFrame, **bootstrap) -> pd.DataFrame:
    """Per model over the frames with moving objects in view: mean share, mean area and their
    ratio, "attribution on moving objects relative to their area" (1: no preference, < 1: the
    model looks at them less than their area would suggest), with ``ci_low`` and ``ci_high``,
    the ratio's block-bootstrap interval over frames (``bootstrap``: arguments of
    :func:`~avo_xai.stats.bootstrap.block_bootstrap`)."""
    rows = []
    ci = model_intervals(table, RATIO, **bootstrap).set_index("model")
    for model, g in table.groupby("model", sort=False):
        seen = g[g["moving_area"] > 0]
        share = float(seen["moving_share"].mean()) if len(seen) else np.nan
        area = float(seen["moving_area"].mean()) if len(seen) else np.nan
        rows.append({"model": model, "frames": len(g), "frames_with_moving_objects": len(seen),
                     "mean_share": share, "mean_area": area,
                     "share_to_area_ratio": share / area if len(seen) and area > 0 else np.nan,
                     "ci_low": ci.loc[model, "ci_low"], "ci_high": ci.loc[model, "ci_high"],
                     "note": ci.loc[model, "note"]})
    return pd.DataFrame(rows)


def moving_differences(table: pd.DataFrame, **bootstrap) -> pd.DataFrame:
    """Paired differences of ``share_to_area_ratio`` between every pair of models (model_a
    minus model_b over the frames both have, the same frame blocks for both), with interval
    and ``significant``; the columns of :data:`~avo_xai.stats.bootstrap.DIFFERENCE_COLUMNS`."""
    return frame_differences(table, RATIO, **bootstrap)
