"""What an edit does to one pair's estimate: the rows of effects.csv and their statistics over
frames, shared by the counterfactual of whole edits and the removal of each object alone."""

from __future__ import annotations

import numpy as np
import pandas as pd

from avo_xai.geometry import rotation_angle, se3_exp
from avo_xai.stats.bootstrap import (
    FrameStatistic,
    frame_differences,
    mean,
    model_intervals,
    ratio_of_means,
)

#: the per-frame columns of effects.csv, after model, frame, edit, context
EFFECT_COLUMNS = ("moving_area", "edited_area", "orig_trans_m", "edited_trans_m", "orig_tz_m", "edited_tz_m",
                  "orig_yaw_deg", "edited_yaw_deg", "orig_trans_error_m", "edited_trans_error_m",
                  "orig_rot_error_deg", "edited_rot_error_deg", "delta_trans_m", "delta_rot_deg",
                  "trans_error_change_m", "rot_error_change_deg")
#: effects.csv's flag of a pair whose edit marks pixels (edited_area > 0) but leaves every pixel
#: of both frames as it was (inpainting with nothing left to fill from, an edit that failed):
#: its zero effect measures nothing, so the summary leaves it out
NO_PIXEL_FLAG = "edit_changed_no_pixel"

#: the statistics of the summary, each over the frames of the range (means, or a ratio of means)
STATISTICS = {
    "delta_trans_m": FrameStatistic(("delta_trans_m",), mean),
    "delta_rot_deg": FrameStatistic(("delta_rot_deg",), mean),
    "relative_delta_trans": FrameStatistic(("delta_trans_m", "orig_trans_m"), ratio_of_means),
    "trans_error_change_m": FrameStatistic(("trans_error_change_m",), mean),
    "rot_error_change_deg": FrameStatistic(("rot_error_change_deg",), mean),
    "delta_trans_m_with_moving": FrameStatistic(("delta_trans_m", "with_moving"), ratio_of_means, over="with_moving"),
    "delta_trans_m_without_moving": FrameStatistic(("delta_trans_m", "without_moving"), ratio_of_means,
                                                   over="without_moving"),
}
STATISTIC_WORDS = {
    "delta_trans_m": "change of the translation (m a frame)",
    "delta_rot_deg": "change of the rotation (deg a frame)",
    "relative_delta_trans": "change of the translation over the original translation",
    "trans_error_change_m": "change of the translation error (edited - original, m)",
    "rot_error_change_deg": "change of the rotation error (edited - original, deg)",
    "delta_trans_m_with_moving": "change of the translation on frames with moving objects (m)",
    "delta_trans_m_without_moving": "change of the translation on frames without moving objects (m)",
}


def _motion(xi: np.ndarray) -> np.ndarray:
    return se3_exp(np.asarray(xi, np.float64).reshape(-1, 6))


def effect_rows(name: str, frames: list[int], xi_orig: np.ndarray, xi_edit: np.ndarray, sequence,
                moving_area: np.ndarray, edited_area: np.ndarray, edit: str, context: str,
                no_pixel: np.ndarray | None = None) -> pd.DataFrame:
    """The rows of effects.csv for one model: estimates (as xi and in words), their errors
    against the ground truth (NaN without it) and the changes. ``no_pixel``: per frame, whether
    the pair's edit marked pixels but changed none (:data:`NO_PIXEL_FLAG`; False when None)."""
    from avo_xai.evaluation.prediction import yaw_deg

    est_o, est_e = _motion(xi_orig), _motion(xi_edit)
    out = pd.DataFrame({"model": name, "frame": frames, "edit": edit, "context": context,
                        "moving_area": moving_area, "edited_area": edited_area,
                        NO_PIXEL_FLAG: np.zeros(len(frames), bool) if no_pixel is None
                        else np.asarray(no_pixel, bool)})
    for tag, est in (("orig", est_o), ("edited", est_e)):
        out[f"{tag}_trans_m"] = np.linalg.norm(est[:, :3, 3], axis=1)
        out[f"{tag}_tz_m"] = est[:, 2, 3]
        out[f"{tag}_yaw_deg"] = yaw_deg(est)
    nan = np.full(len(frames), np.nan)
    errors = {"orig": (nan, nan), "edited": (nan, nan)}
    if sequence.has_ground_truth:
        gt = sequence.relative_poses()[np.asarray(frames) - 1]
        for tag, est in (("orig", est_o), ("edited", est_e)):
            trans = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
            rot = np.degrees(rotation_angle(np.einsum("nji,njk->nik", gt[:, :3, :3], est[:, :3, :3])))
            errors[tag] = (trans, rot)
    out["orig_trans_error_m"], out["orig_rot_error_deg"] = errors["orig"]
    out["edited_trans_error_m"], out["edited_rot_error_deg"] = errors["edited"]
    out["delta_trans_m"] = np.linalg.norm(est_e[:, :3, 3] - est_o[:, :3, 3], axis=1)
    out["delta_rot_deg"] = np.degrees(rotation_angle(np.einsum("nji,njk->nik", est_o[:, :3, :3], est_e[:, :3, :3])))
    out["trans_error_change_m"] = out["edited_trans_error_m"] - out["orig_trans_error_m"]
    out["rot_error_change_deg"] = out["edited_rot_error_deg"] - out["orig_rot_error_deg"]
    for tag, xi in (("orig", xi_orig), ("edited", xi_edit)):
        for i in range(6):
            out[f"{tag}_xi_{i}"] = xi[:, i]
    return out


def _with_indicators(effects: pd.DataFrame) -> pd.DataFrame:
    out = effects.copy()
    known = out["moving_area"].notna()
    out["with_moving"] = np.where(known, (out["moving_area"] > 0).astype(float), np.nan)
    out["without_moving"] = np.where(known, 1.0 - out["with_moving"], np.nan)
    return out


def measured(effects: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``effects`` that measure an edit: without those whose edit marked pixels but
    changed none (:data:`NO_PIXEL_FLAG`; a table without the column keeps every row)."""
    if NO_PIXEL_FLAG not in effects.columns:
        return effects
    flag = effects[NO_PIXEL_FLAG]
    flag = flag if flag.dtype == bool else flag.astype(str).str.lower().isin(("true", "1", "1.0"))
    return effects[~flag.to_numpy()]


def _per_edit(effects: pd.DataFrame, fn) -> pd.DataFrame:
    parts = []
    for edit, g in measured(effects).groupby("edit", sort=False):
        part = fn(_with_indicators(g))
        part.insert(0, "edit", edit)
        parts.append(part)
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def effect_summary(effects: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    """Per edit, model and statistic of :data:`STATISTICS`: frames, estimate and its
    block-bootstrap interval (NaN where the data cannot give it: no ground truth, no masks)."""
    return _per_edit(effects, lambda g: model_intervals(g, STATISTICS, seed=seed))


def effect_differences(effects: pd.DataFrame, seed: int = 0) -> pd.DataFrame:
    """Per edit, paired differences of every statistic between every pair of models (the same
    frame blocks for both), with ``significant``; empty for one model."""
    if effects["model"].nunique() < 2:
        return pd.DataFrame()
    return _per_edit(effects, lambda g: frame_differences(g, STATISTICS, seed=seed))
