"""Do the maps point at what the estimate depends on? Attribution mass against causal effects.

For every object of a pair the counterfactual analysis knows its effect: how far the explained
target moves when the object is removed (exactly, by re-rendering the built-in world without it;
approximately, by inpainting, on real frames). An attribution method agrees with the
interventions when its mass on an object predicts that effect. Per model and method:

- ``spearman``: the rank correlation of the absolute mass (the map summed over the object's
  pixels in both frames) with the absolute effect, over all objects, with a block-bootstrap
  interval over frames (objects of one frame share its scene and state);
- ``top_share``: the share of frames (with two objects or more) whose top-mass object is the
  top-effect one, beside ``chance_share``, what picking an object at random gives;
- ``sign_agreement``: the share of objects whose signed mass predicts the sign of the effect.
  Removing an object takes away what the map credits it with, so a positive mass predicts a
  negative effect (the target falls);
- paired differences of ``spearman`` between methods, on the same frame resamples.

A method whose ``spearman`` interval holds 0 is flagged: its maps do not rank the objects by what
they do. Without an interval (too few frames) a method is neither flagged nor cleared.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd

from avo_xai.stats.bootstrap import block_bootstrap, paired_difference

#: the columns of objects.csv
OBJECT_COLUMNS = ("model", "method", "frame", "object_id", "object_class", "area", "x_min", "x_max", "y_min",
                  "y_max", "mass_abs", "mass_signed", "effect")
#: the columns of agreement.csv
AGREEMENT_COLUMNS = ("model", "method", "spearman", "spearman_lo", "spearman_hi", "top_share", "chance_share",
                     "sign_agreement", "n_objects", "n_frames", "flagged")
DIFFERENCE_COLUMNS = ("model", "method_a", "method_b", "difference", "low", "high", "significant")


def object_masses(attr_prev: np.ndarray, attr_cur: np.ndarray, cover_prev: np.ndarray,
                  cover_cur: np.ndarray) -> tuple[float, float]:
    """(absolute, signed) mass of one object: the map of each frame, summed over channels, times
    the share of each map pixel the object covers in that frame, summed over both frames."""
    a_prev, a_cur = np.asarray(attr_prev).reshape(-1, *cover_prev.shape), np.asarray(attr_cur).reshape(-1, *cover_cur.shape)
    signed = float((a_prev.sum(0) * cover_prev).sum() + (a_cur.sum(0) * cover_cur).sum())
    absolute = float((np.abs(a_prev).sum(0) * cover_prev).sum() + (np.abs(a_cur).sum(0) * cover_cur).sum())
    return absolute, signed


def _ranks(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Average ranks of each row over its valid entries (NaN elsewhere)."""
    from scipy.stats import rankdata

    return rankdata(np.where(valid, x, np.nan), axis=-1, nan_policy="omit")


def spearman_rows(x: np.ndarray, y: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Spearman's rho of each row (the last axis) over its valid entries; NaN for a row with fewer
    than three valid entries or a constant side."""
    rx, ry = _ranks(x, valid), _ranks(y, valid)
    count = valid.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        dx = rx - np.nansum(rx, -1, keepdims=True) / count[..., None]
        dy = ry - np.nansum(ry, -1, keepdims=True) / count[..., None]
        rho = np.nansum(dx * dy, -1) / np.sqrt(np.nansum(dx * dx, -1) * np.nansum(dy * dy, -1))
    return np.where(count >= 3, rho, np.nan)


def _spearman_statistic(mass: np.ndarray, effect: np.ndarray, valid: np.ndarray) -> np.ndarray:
    b = mass.shape[0]
    return spearman_rows(mass.reshape(b, -1), effect.reshape(b, -1), valid.reshape(b, -1))


def _padded(group: pd.DataFrame, frames: list[int], column: str) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the objects' values of ``column`` in a row padded with zeros, and which are real."""
    width = max(1, int(group.groupby("frame").size().max())) if len(group) else 1
    values, valid = np.zeros((len(frames), width)), np.zeros((len(frames), width), bool)
    index = {f: k for k, f in enumerate(frames)}
    for f, g in group.groupby("frame", sort=False):
        k = index[f]
        v = g[column].to_numpy(float)
        values[k, :len(v)], valid[k, :len(v)] = v, True
    return values, valid


def _top_share(group: pd.DataFrame) -> tuple[float, float]:
    hits, chance = [], []
    for _, g in group.groupby("frame"):
        if len(g) < 2 or not (g.effect.abs() > 0).any():
            continue
        hits.append(float(g.mass_abs.to_numpy().argmax() == g.effect.abs().to_numpy().argmax()))
        chance.append(1.0 / len(g))
    return (float(np.mean(hits)), float(np.mean(chance))) if hits else (math.nan, math.nan)


def _sign_agreement(group: pd.DataFrame) -> float:
    keep = (group.effect != 0) & (group.mass_signed != 0)
    if not keep.any():
        return math.nan
    return float((np.sign(-group.mass_signed[keep]) == np.sign(group.effect[keep])).mean())


def agreement_scores(objects: pd.DataFrame, seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``agreement.csv`` and the paired differences between methods, from ``objects.csv``'s rows."""
    rows, diffs = [], []
    for model, by_model in objects.groupby("model", sort=False):
        frames = sorted(by_model.frame.unique())
        padded = {}
        for method, g in by_model.groupby("method", sort=False):
            g = g.sort_values(["frame", "object_id"])
            mass, valid = _padded(g, frames, "mass_abs")
            effect, _ = _padded(g, frames, "effect")
            padded[method] = (mass, np.abs(effect), valid)
            iv = block_bootstrap(_spearman_statistic, mass, np.abs(effect), valid, seed=seed)
            top, chance = _top_share(g)
            rows.append({"model": model, "method": method, "spearman": iv.estimate,
                         # a correlation lies in [-1, 1]; the expanded percentiles of few blocks can pass it
                         "spearman_lo": max(iv.low, -1.0) if iv.low == iv.low else iv.low,
                         "spearman_hi": min(iv.high, 1.0) if iv.high == iv.high else iv.high, "top_share": top, "chance_share": chance,
                         "sign_agreement": _sign_agreement(g), "n_objects": len(g), "n_frames": len(frames),
                         # no interval (too few frames): neither flagged nor cleared
                         "flagged": iv.holds_zero if iv.defined else None})
        for a, b in itertools.combinations(padded, 2):
            iv = paired_difference(_spearman_statistic, padded[a], padded[b], seed=seed)
            diffs.append({"model": model, "method_a": a, "method_b": b, "difference": iv.estimate, "low": iv.low,
                          "high": iv.high, "significant": iv.significant if iv.defined else None})
    return pd.DataFrame(rows, columns=AGREEMENT_COLUMNS), pd.DataFrame(diffs, columns=DIFFERENCE_COLUMNS)


def ranking(agreement: pd.DataFrame) -> pd.DataFrame:
    """Methods per model, best agreement first."""
    return agreement.sort_values(["model", "spearman"], ascending=[True, False], na_position="last")


def class_timeline(classes: pd.DataFrame) -> pd.DataFrame:
    """Per model, method and frame: the class with the most attribution mass (what ``consistency``
    reports) beside the class whose removal moves the target most (the causal one)."""
    rows = []
    for (model, method, frame), g in classes.groupby(["model", "method", "frame"], sort=False):
        salient = g.loc[g.mass_abs.idxmax(), "object_class"] if g.mass_abs.notna().any() else None
        causal = g.loc[g.effect.abs().idxmax(), "object_class"] if g.effect.notna().any() else None
        rows.append({"model": model, "method": method, "frame": frame, "salient_class": salient,
                     "causal_class": causal, "agree": salient == causal})
    return pd.DataFrame(rows, columns=["model", "method", "frame", "salient_class", "causal_class", "agree"])
