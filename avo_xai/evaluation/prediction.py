"""The prediction beside its explanation: per frame, the model's estimated motion against the
ground truth (speed, yaw rate, the errors of the full relative pose), a per-model summary, and a
banner for a model used on data other than what it was trained on.

A map explains the pose the model *estimated*; where that pose is wrong, the map explains a wrong
pose. These tables put the two side by side.

Conventions: frame t is the pair (t-1, t); its estimate is ``exp(xi_t)`` (se(3), translation
first, :func:`~avo_xai.geometry.se3_exp`) and its ground truth ``inv(P_{t-1}) P_t``
(:meth:`~avo_xai.data.kitti.KittiSequence.relative_poses`, row t-1). Speed is the norm of the
relative translation in metres a frame. Yaw is the rotation about the camera's vertical axis:
the KITTI camera's y axis points down, so yaw is the heading change of the optical axis (z) in
the x-z plane, ``atan2(R[0, 2], R[2, 2])``, in degrees a frame; positive turns the view toward
+x, a right turn (clockwise seen from above).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.geometry import rotation_angle, se3_exp

#: the columns of :func:`prediction_table`, in order
COLUMNS = ("model", "frame", "est_speed_m", "gt_speed_m", "speed_error_m", "est_yaw_rate_deg",
           "gt_yaw_rate_deg", "yaw_error_deg", "trans_error_m", "rot_error_deg")

#: a measured speed ratio (mean estimate over mean truth) this far from 1 is called out
SPEED_RATIO_TOLERANCE = 0.25


def yaw_deg(pose: np.ndarray) -> np.ndarray:
    """Yaw in degrees of (..., 4, 4) poses or (..., 3, 3) rotations: the heading change of the
    camera's optical axis about its vertical (y, pointing down) axis; positive is a right turn."""
    rot = np.asarray(pose, dtype=np.float64)[..., :3, :3]
    return np.degrees(np.arctan2(rot[..., 0, 2], rot[..., 2, 2]))


def _xi_rows(xi_source: Any, frames: list[int]) -> np.ndarray:
    """(len(frames), 6) float64 xi of ``frames`` from a RecurrentContext (``xi_at``) or a
    mapping frame -> xi."""
    rows = []
    for t in frames:
        try:
            xi = xi_source.xi_at(t) if hasattr(xi_source, "xi_at") else xi_source[t]
        except (IndexError, KeyError):
            raise AvoXaiError(f"no estimate for frame {t}: the model's context or xi table does not cover it; "
                              "run the model over frames 0 through the range") from None
        if hasattr(xi, "detach"):
            xi = xi.detach().cpu().double().numpy()
        xi = np.asarray(xi, dtype=np.float64).reshape(-1)
        if xi.shape != (6,):
            raise AvoXaiError(f"the estimate of frame {t} has {xi.size} values; xi is a 6-vector (translation "
                              "first, rotation second)")
        rows.append(xi)
    out = np.stack(rows) if rows else np.zeros((0, 6))
    if not np.all(np.isfinite(out)):
        bad = frames[int(np.flatnonzero(~np.isfinite(out).all(axis=1))[0])]
        raise NumericalError(f"the model's estimate of frame {bad} is NaN or infinite; check the checkpoint "
                             "and the input frames")
    return out


def prediction_table(xi_source: Any, sequence, frames: Iterable[int], model_name: str) -> pd.DataFrame:
    """Per frame of ``frames`` (each >= 1): the model's estimated speed and yaw rate, the ground
    truth's, and the errors (columns :data:`COLUMNS`).

    ``xi_source``: a :class:`~avo_xai.inference.recurrent.RecurrentContext` (``xi_at(frame)``)
    or a mapping frame -> xi (6 values, se(3), translation first). ``trans_error_m`` is
    ``|t_est - t_gt|``, ``rot_error_deg`` the angle of ``R_gt^T R_est``; errors are estimate
    minus truth. A sequence without ground truth gives the estimate columns and NaN elsewhere."""
    frames = [int(t) for t in frames]
    if any(t < 1 for t in frames):
        raise AvoXaiError("frame 0 has no previous frame, so no estimated motion; start the frames at 1")
    est = se3_exp(_xi_rows(xi_source, frames))  # (T, 4, 4)
    table = pd.DataFrame({"model": model_name, "frame": frames}, columns=["model", "frame"])
    table["est_speed_m"] = np.linalg.norm(est[:, :3, 3], axis=1)
    table["est_yaw_rate_deg"] = yaw_deg(est)
    nan = np.full(len(frames), np.nan)
    gt_speed = gt_yaw = trans_err = rot_err = nan
    if sequence is not None and sequence.has_ground_truth and frames:
        rel = sequence.relative_poses()
        if max(frames) > len(rel):
            raise AvoXaiError(f"frame {max(frames)} is beyond the ground truth of sequence {sequence.seq} "
                              f"({len(rel) + 1} poses); choose frames below {len(rel) + 1}")
        gt = rel[np.asarray(frames) - 1]
        gt_speed = np.linalg.norm(gt[:, :3, 3], axis=1)
        gt_yaw = yaw_deg(gt)
        trans_err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
        rot_err = np.degrees(rotation_angle(np.einsum("nji,njk->nik", gt[:, :3, :3], est[:, :3, :3])))
    table["gt_speed_m"] = gt_speed
    table["speed_error_m"] = table["est_speed_m"] - gt_speed
    table["gt_yaw_rate_deg"] = gt_yaw
    table["yaw_error_deg"] = table["est_yaw_rate_deg"] - gt_yaw
    table["trans_error_m"] = trans_err
    table["rot_error_deg"] = rot_err
    return table[list(COLUMNS)]


def predict_frames(models: Mapping[str, tuple[Any, Any]], sequence, frames: range,
                   progress: bool = False) -> pd.DataFrame:
    """:func:`prediction_table` of every model (name -> (model, checkpoint or card)) over
    ``frames``: one forward pass per model from frame 0 (the recurrent state starts at the
    sequence start, as in the attribution engine)."""
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context

    stacks: dict[tuple[int, int], Any] = {}
    tables = []
    for name, (model, ckpt) in models.items():
        size = tuple(ckpt.input_size)
        if size not in stacks:
            stacks[size] = FrameStack.load(sequence, range(0, frames.stop), size, progress)
        model.eval()
        context = run_context(model, stacks[size], progress=progress, keep_states=False)
        tables.append(prediction_table(context, sequence, frames, name))
    return pd.concat(tables, ignore_index=True)


def prediction_summary(table: pd.DataFrame) -> pd.DataFrame:
    """Per model: frames, mean estimated and true speed, their ratio (mean estimate over mean
    truth: 1 is the right scale), mean |speed error|, median |yaw error|, mean translation and
    median rotation error of the relative pose (NaN where there is no ground truth)."""
    rows = []
    for model, g in table.groupby("model", sort=False):
        seen = g[g["gt_speed_m"].notna()]
        gt_mean = float(seen["gt_speed_m"].mean()) if len(seen) else np.nan
        est_seen = float(seen["est_speed_m"].mean()) if len(seen) else np.nan
        rows.append({
            "model": model, "frames": len(g), "frames_with_ground_truth": len(seen),
            "mean_est_speed_m": float(g["est_speed_m"].mean()),
            "mean_gt_speed_m": gt_mean,
            "speed_ratio": est_seen / gt_mean if len(seen) and gt_mean > 0 else np.nan,
            "mean_abs_speed_error_m": float(seen["speed_error_m"].abs().mean()) if len(seen) else np.nan,
            "mean_abs_est_yaw_rate_deg": float(g["est_yaw_rate_deg"].abs().mean()),
            "mean_abs_gt_yaw_rate_deg": float(seen["gt_yaw_rate_deg"].abs().mean()) if len(seen) else np.nan,
            "median_abs_yaw_error_deg": float(seen["yaw_error_deg"].abs().median()) if len(seen) else np.nan,
            "mean_trans_error_m": float(seen["trans_error_m"].mean()) if len(seen) else np.nan,
            "median_rot_error_deg": float(seen["rot_error_deg"].median()) if len(seen) else np.nan,
        })
    return pd.DataFrame(rows)


def _domain(text: str | None) -> str | None:
    """What kind of data a provenance or data label names: ``builtin``, ``kitti``, the text
    itself for anything else, None when unknown."""
    if not text or not str(text).strip():
        return None
    low = str(text).lower()
    if "built-in synthetic" in low:
        return "builtin"
    if "kitti" in low:
        return "kitti"
    return low.strip()


def _measured(table: pd.DataFrame | None, name: str | None) -> tuple[str, float] | None:
    """("estimates X m a frame where the truth is Y m (xR)", R) from the table's rows of
    ``name`` (or its only model), or None without ground truth."""
    if table is None or not len(table):
        return None
    rows = table
    if name is not None and name in set(table["model"]):
        rows = table[table["model"] == name]
    elif table["model"].nunique() > 1:
        return None
    summary = prediction_summary(rows).iloc[0]
    if not np.isfinite(summary["speed_ratio"]):
        return None
    n = int(summary["frames_with_ground_truth"])
    return (f"on {n} frame{'s' if n != 1 else ''} here it estimates {summary['mean_est_speed_m']:.2f} m a frame "
            f"where the truth is {summary['mean_gt_speed_m']:.2f} m (x{summary['speed_ratio']:.2f})",
            float(summary["speed_ratio"]))


def out_of_distribution(checkpoint_or_card: Any, data_label: str, table: pd.DataFrame | None = None,
                        name: str | None = None) -> str | None:
    """A banner sentence when a model is used on data other than what it was trained on, else
    None. ``table``: a :func:`prediction_table` (of this model, or several with ``name``) whose
    measured speeds go into the sentence.

    The training data is the checkpoint's ``provenance["data"]``; data kinds compare as the
    built-in synthetic world (any seed), KITTI, or the label's exact text. A model whose
    training data is unknown (a :class:`~avo_xai.models.protocol.ModelCard`: a DeepVO-pytorch
    state_dict or the user's own module) gets a milder note only where the table shows its
    speed off by more than :data:`SPEED_RATIO_TOLERANCE`; otherwise None: nothing is known to
    be wrong."""
    prov = getattr(checkpoint_or_card, "provenance", None) or {}
    trained = prov.get("data")
    if name is None and table is not None and len(table) and table["model"].nunique() == 1:
        name = str(table["model"].iloc[0])
    name = name or getattr(checkpoint_or_card, "arch", None) or "the model"
    measured = _measured(table, name)
    trained_kind, data_kind = _domain(trained), _domain(data_label)
    if trained_kind is None:
        if measured is None or abs(measured[1] - 1.0) <= SPEED_RATIO_TOLERANCE:
            return None
        return (f"{name}'s training data is unknown, and {measured[0]}: its maps may explain wrong poses; "
                "check its errors before reading them.")
    if data_kind is None or trained_kind == data_kind:
        return None
    where = f"{data_label}" if data_label else "other data"
    lead = f"{name} was trained on {trained} only and is used here on {where}"
    if measured is None:
        return (f"{lead}: without ground truth its poses here cannot be checked, and its maps may explain "
                "wrong poses.")
    sentence, ratio = measured
    if abs(ratio - 1.0) > SPEED_RATIO_TOLERANCE:
        return f"{lead}: {sentence}, so its maps explain wrong poses."
    return f"{lead}: {sentence}; check its errors before trusting its maps."


def panel_caption(row: Mapping[str, Any] | pd.Series) -> str:
    """Short text for a panel: ``est 0.58 m, +0.3 deg | gt 1.04 m, +0.1 deg | err -0.46 m,
    +0.2 deg`` (speed a frame, yaw rate a frame); without ground truth ``... | no ground truth``."""
    def num(key: str) -> float:
        v = row.get(key) if hasattr(row, "get") else row[key]
        return float(v) if v is not None and pd.notna(v) else float("nan")

    est = f"est {num('est_speed_m'):.2f} m, {num('est_yaw_rate_deg'):+.1f} deg"
    if not np.isfinite(num("gt_speed_m")):
        return f"{est} | no ground truth"
    gt = f"gt {num('gt_speed_m'):.2f} m, {num('gt_yaw_rate_deg'):+.1f} deg"
    err = f"err {num('speed_error_m'):+.2f} m, {num('yaw_error_deg'):+.1f} deg"
    return f"{est} | {gt} | {err}"


__all__ = ["COLUMNS", "SPEED_RATIO_TOLERANCE", "out_of_distribution", "panel_caption", "predict_frames",
           "prediction_summary", "prediction_table", "yaw_deg"]
