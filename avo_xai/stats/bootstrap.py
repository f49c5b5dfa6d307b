"""Confidence intervals over frames: a seeded, vectorised circular block bootstrap.

Consecutive frames of a sequence are autocorrelated (the same scene, the same recurrent state),
so resampling single frames would treat n correlated frames as n independent ones and give
intervals that are too narrow. The bootstrap here resamples blocks of consecutive frames.

Circular blocks (Politis and Romano 1992) rather than moving blocks: wrapping the series into a
circle gives every frame the same chance of being drawn, so the resampled means centre on the
sample mean; moving blocks draw the first and last frames of a range less often than the
middle ones.

What matters here is coverage, not the bootstrap variance as such. The block length that
minimises the error of the bootstrap variance (the Politis-White rule) leaves that variance
biased low, and a short series is cut into few blocks, so plain percentile intervals of a few
dozen correlated frames are too narrow. Two things answer that, both in the spirit of the
fixed-bandwidth ("fixed-b") treatment of autocorrelation-robust intervals: the automatic block
is twice the Politis-White length (less bias, fewer blocks), and the percentiles are expanded
as in Hesterberg's expanded percentile interval, with the number of blocks in place of the
number of observations (t quantiles with blocks - 1 degrees of freedom). ``expand=False`` and a
fixed ``block`` give the plain percentile interval.

Statistics are recomputed on resampled rows, not averaged per frame, so that ratios of means
(mean share / mean area) and entropies come out right. A statistic takes the resampled arrays
with a leading resample axis, ``(B, n)`` or ``(B, n, ...)``, and returns ``(B,)``; the estimate
is the same statistic on the original arrays as a batch of one. Intervals are percentile
intervals of the resampled statistic.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from arch.bootstrap import CircularBlockBootstrap, optimal_block_length

from avo_xai.errors import AvoXaiError

Statistic = Callable[..., np.ndarray]  # (B, n, ...) arrays -> (B,)

N_BOOT = 2000
LEVEL = 0.95
# index and gathered arrays of one chunk stay below this many elements, so that a long sequence
# (thousands of frames) bootstraps in bounded memory
_CHUNK_ELEMENTS = 1 << 21


@dataclass(frozen=True)
class Interval:
    """A statistic's estimate and its bootstrap interval at ``level`` (NaN bounds: undefined)."""

    estimate: float
    low: float
    high: float
    level: float = LEVEL
    block: int = 1
    n_boot: int = N_BOOT
    frames: int = 0

    @property
    def holds_zero(self) -> bool:
        """The interval contains 0 (False for an undefined interval)."""
        return bool(self.low <= 0.0 <= self.high)

    @property
    def significant(self) -> bool:
        """The interval excludes 0: for a difference, the two sides differ at ``level``."""
        return bool(self.low > 0.0 or self.high < 0.0)

    def describe(self, digits: int = 3) -> str:
        """``-0.12 [95 % CI -0.3, 0.05]``, the form the reports use."""
        return (f"{self.estimate:.{digits}g} [{100 * self.level:g} % CI {self.low:.{digits}g}, "
                f"{self.high:.{digits}g}]")


#: the shortest series arch's Politis-White estimate takes
MIN_PW_FRAMES = 11


# -- block length ---------------------------------------------------------------------------------
def cube_root_block(n: int) -> int:
    """The textbook rate rule ceil(n^(1/3)): right order of growth, blind to how correlated the
    series is (too short for slowly varying series)."""
    return max(1, math.ceil(n ** (1.0 / 3.0)))


def auto_block_length(x: np.ndarray) -> int:
    """Data-driven circular-block length of one series: the Politis and White (2004) rule as
    corrected by Patton, Politis and White (2009), from ``arch.bootstrap``; 1 for a series too
    short to estimate it (fewer than 11 values), constant, or without correlation."""
    x = np.asarray(x, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if len(x) < MIN_PW_FRAMES or float(np.ptp(x)) == 0.0:
        return 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        b = float(optimal_block_length(x)["circular"].iloc[0])
    return int(max(1, math.ceil(b))) if math.isfinite(b) else 1


def default_block(*arrays) -> int:
    """The automatic block of :func:`block_bootstrap`: twice the longest Politis-White length
    over every column of the arrays (the slowest-varying input sets how far apart frames must
    be to count as independent), at most a third of the frames so that at least three blocks
    remain."""
    arrays = _as_arrays(arrays)
    n = len(arrays[0])
    pw = 1
    for a in arrays:
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
            continue
        for col in a.reshape(n, -1).T:
            pw = max(pw, auto_block_length(col.astype(float)))
    return int(max(1, min(2 * pw, n // 3)))


# -- resampling -----------------------------------------------------------------------------------
def block_indices(n: int, block: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """``(n_boot, n)`` frame indices of circular-block resamples (``arch.bootstrap``'s
    CircularBlockBootstrap): blocks of ``block`` consecutive frames from uniform starts,
    wrapping past the last frame to the first, cut to ``n``."""
    bs = CircularBlockBootstrap(block, np.arange(n), seed=rng)
    return np.stack([data[0][0] for data in bs.bootstrap(n_boot)])


def _as_arrays(arrays: Sequence) -> list[np.ndarray]:
    out = [np.asarray(a) for a in arrays]
    if not out:
        raise AvoXaiError("block_bootstrap needs at least one array; pass the per-frame values")
    n = len(out[0]) if out[0].ndim else 0
    if any(a.ndim == 0 or len(a) != n for a in out):
        raise AvoXaiError(f"the arrays to bootstrap differ in length ({[a.shape for a in out]}); give one "
                          "value per frame in each, frames in the same order")
    if any(np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all() for a in out):
        raise AvoXaiError("the values to bootstrap hold NaN or infinity; leave those frames out first")
    return out


def _expanded_alpha(level: float, blocks: float) -> float:
    """The lower tail probability of the expanded percentile interval: the normal quantile that
    matches sqrt(k / (k - 1)) times the t quantile with k - 1 degrees of freedom, k blocks."""
    from scipy.special import ndtr, stdtrit  # scipy.stats would cost a much slower import

    df = blocks - 1.0
    t = stdtrit(df, 0.5 + 0.5 * level)
    return float(ndtr(-math.sqrt(blocks / df) * t))


def block_bootstrap(statistic: Statistic, *arrays, block: int | None = None, n_boot: int = N_BOOT,
                    level: float = LEVEL, seed: int = 0, expand: bool = True) -> Interval:
    """Estimate and percentile interval of ``statistic`` over frames (the first axis of every
    array) by the circular block bootstrap; ``block=None`` picks the length from the data
    (:func:`default_block`), ``expand`` widens the percentiles for the number of blocks (see
    the module). Resamples where the statistic is undefined (NaN, e.g. no frame with moving
    objects drawn) are left out of the percentiles; fewer than two blocks give NaN bounds.
    Seeded: the same inputs give the same interval. The statistic is evaluated on all
    resamples at once (in chunks), so the indices are drawn first.""" 
    arrays = _as_arrays(arrays)
    if not 0.0 < level < 1.0:
        raise AvoXaiError(f"level {level} is not a probability; give e.g. 0.95")
    if int(n_boot) < 1:
        raise AvoXaiError(f"n_boot {n_boot} is below 1; give the number of resamples, e.g. 2000")
    n = len(arrays[0])
    if n == 0:
        raise AvoXaiError("no frames to bootstrap; give at least two frames")
    estimate = float(np.asarray(statistic(*[a[None] for a in arrays]), dtype=float).reshape(-1)[0])
    if block is None:
        block = default_block(*arrays)
    elif not 1 <= int(block) <= n:
        raise AvoXaiError(f"block length {block} is outside 1..{n} (the number of frames); give a shorter block")
    block, n_boot = int(block), int(n_boot)
    blocks = n / block
    undefined = Interval(estimate, math.nan, math.nan, level, block, n_boot, n)
    if blocks < 2:
        return undefined
    idx = block_indices(n, block, n_boot, np.random.default_rng(seed))
    width = max(int(np.prod(a.shape[1:], dtype=int)) for a in arrays)
    step = max(1, _CHUNK_ELEMENTS // (n * width))
    values = np.concatenate([np.asarray(statistic(*[a[idx[s: s + step]] for a in arrays]), dtype=float).reshape(-1)
                             for s in range(0, n_boot, step)])
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return undefined
    alpha = _expanded_alpha(level, blocks) if expand else 0.5 * (1.0 - level)
    low, high = np.quantile(values, [alpha, 1.0 - alpha])
    return Interval(estimate, float(low), float(high), level, block, n_boot, n)


def paired_difference(statistic: Statistic, a_arrays: Sequence, b_arrays: Sequence, block: int | None = None,
                      n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0, expand: bool = True) -> Interval:
    """``statistic(a) - statistic(b)`` with its interval, both sides resampled with the SAME
    frame blocks (row k of every array is one frame): the frame-to-frame difficulty both models
    share cancels, so the interval is that of the difference, not of two separate means."""
    a_arrays, b_arrays = list(a_arrays), list(b_arrays)
    k = len(a_arrays)
    if k == 0 or len(b_arrays) != k:
        raise AvoXaiError(f"paired_difference got {k} arrays for one side and {len(b_arrays)} for the other; "
                          "give the same per-frame arrays for both")

    def diff(*xs):
        return np.asarray(statistic(*xs[:k]), dtype=float) - np.asarray(statistic(*xs[k:]), dtype=float)

    return block_bootstrap(diff, *a_arrays, *b_arrays, block=block, n_boot=n_boot, level=level, seed=seed,
                           expand=expand)


# -- batched statistics ---------------------------------------------------------------------------
def mean(x: np.ndarray) -> np.ndarray:
    """Mean over frames of each resample."""
    return x.mean(axis=1)


def std(x: np.ndarray) -> np.ndarray:
    """Population standard deviation over frames of each resample."""
    return x.std(axis=1)


def ratio_of_means(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """mean(num) / mean(den) of each resample (NaN where the denominator is 0)."""
    d = den.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(d != 0, num.sum(axis=1) / np.where(d != 0, d, 1.0), np.nan)


def entropy_bits(*indicators: np.ndarray) -> np.ndarray:
    """Entropy (bits) of a categorical distribution given as one 0/1 indicator array per
    category (each frame has a 1 in exactly one of them), per resample."""
    counts = np.stack([np.asarray(x, dtype=float).sum(axis=1) for x in indicators], axis=-1)
    p = counts / counts.sum(axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return 0.0 - np.where(p > 0, p * np.log2(np.where(p > 0, p, 1.0)), 0.0).sum(axis=-1)


# -- tables of models over frames -----------------------------------------------------------------
@dataclass(frozen=True)
class FrameStatistic:
    """A statistic of a per-frame table: ``fn`` gets the listed columns (frames in order)."""

    columns: tuple[str, ...]
    fn: Statistic


def _frame_rows(g: pd.DataFrame, stat: FrameStatistic, frame: str) -> pd.DataFrame:
    rows = g[[frame, *stat.columns]].dropna()
    if rows[frame].duplicated().any():
        raise AvoXaiError(f"frame {rows[frame][rows[frame].duplicated()].iloc[0]} appears twice for one model; "
                          "average repeated rows of a frame before bootstrapping")
    return rows.sort_values(frame)


def _check_columns(table: pd.DataFrame, needed) -> None:
    missing = [c for c in needed if c not in table.columns]
    if missing:
        raise AvoXaiError(f"the table lacks the column{'s' if len(missing) > 1 else ''} {', '.join(missing)}; "
                          "give one row per model and frame with those columns")


def model_intervals(table: pd.DataFrame, statistics: dict[str, FrameStatistic], model: str = "model",
                    frame: str = "frame", **bootstrap) -> pd.DataFrame:
    """Per model and statistic: frames, estimate, ci_low, ci_high, block."""
    _check_columns(table, {model, frame, *(c for s in statistics.values() for c in s.columns)})
    rows = []
    for name, g in table.groupby(model, sort=False):
        for stat_name, stat in statistics.items():
            r = _frame_rows(g, stat, frame)
            iv = _interval_or_nan(stat.fn, [r[c].to_numpy() for c in stat.columns], None, bootstrap)
            rows.append({model: name, "statistic": stat_name, "frames": iv.frames, "estimate": iv.estimate,
                         "ci_low": iv.low, "ci_high": iv.high, "block": iv.block})
    return pd.DataFrame(rows, columns=[model, "statistic", "frames", "estimate", "ci_low", "ci_high", "block"])


def _interval_or_nan(fn, a, b, bootstrap) -> Interval:
    """The interval, or an undefined one when no frame is left."""
    if len(a[0]) == 0:
        return Interval(math.nan, math.nan, math.nan, bootstrap.get("level", LEVEL), 1,
                        bootstrap.get("n_boot", N_BOOT), 0)
    if b is None:
        return block_bootstrap(fn, *a, **bootstrap)
    return paired_difference(fn, a, b, **bootstrap)


DIFFERENCE_COLUMNS = ["model_a", "model_b", "statistic", "frames", "difference", "ci_low", "ci_high", "level",
                      "block", "significant"]


def frame_differences(table: pd.DataFrame, statistics: dict[str, FrameStatistic], model: str = "model",
                      frame: str = "frame", **bootstrap) -> pd.DataFrame:
    """Paired differences (model_a minus model_b) of every statistic between every pair of
    models, in the table's model order, over the frames both models have; one row each with
    DIFFERENCE_COLUMNS. ``bootstrap``: block, n_boot, level, seed of :func:`block_bootstrap`."""
    _check_columns(table, {model, frame, *(c for s in statistics.values() for c in s.columns)})
    groups = dict(list(table.groupby(model, sort=False)))
    rows = []
    for a, b in itertools.combinations(groups, 2):
        for stat_name, stat in statistics.items():
            ra, rb = _frame_rows(groups[a], stat, frame), _frame_rows(groups[b], stat, frame)
            both = ra.merge(rb, on=frame, suffixes=("_a", "_b"))
            iv = _interval_or_nan(stat.fn, [both[f"{c}_a"].to_numpy() for c in stat.columns],
                                  [both[f"{c}_b"].to_numpy() for c in stat.columns], bootstrap)
            rows.append({"model_a": a, "model_b": b, "statistic": stat_name, "frames": iv.frames,
                         "difference": iv.estimate, "ci_low": iv.low, "ci_high": iv.high, "level": iv.level,
                         "block": iv.block, "significant": iv.significant})
    return pd.DataFrame(rows, columns=DIFFERENCE_COLUMNS)


# -- deletion AUC ---------------------------------------------------------------------------------
AUC_KEYS = ["method", "kind", "order", "replacement"]


@dataclass
class AucComparison:
    """Deletion-AUC comparisons: ``means`` per (method, kind, order, replacement, model) the
    mean AUC with its interval; ``models`` the paired model differences per (method, kind,
    order, replacement); ``orders`` per (model, method, kind, replacement) the paired
    difference of ``order_a`` (e.g. morf) minus ``order_b`` (e.g. random)."""

    means: pd.DataFrame
    models: pd.DataFrame
    orders: pd.DataFrame


def auc_differences(table: pd.DataFrame, order_a: str = "morf", order_b: str = "random",
                    **bootstrap) -> AucComparison:
    """Block-bootstrap intervals for a deletion-AUC table (columns model, method, frame, kind,
    order, replacement, auc). Rows repeated for one frame (several random orders) are averaged
    first, so that every frame counts once."""
    _check_columns(table, ["model", *AUC_KEYS, "frame", "auc"])
    t = table.groupby(["model", *AUC_KEYS, "frame"], sort=False, as_index=False)["auc"].mean()
    stats = {"auc": FrameStatistic(("auc",), mean)}
    means, models, orders = [], [], []
    for key, g in t.groupby(AUC_KEYS, sort=False):
        head = dict(zip(AUC_KEYS, key))
        m = model_intervals(g, stats, **bootstrap).drop(columns="statistic").rename(columns={"estimate": "mean_auc"})
        means.append(m.assign(**head))
        d = frame_differences(g, stats, **bootstrap).drop(columns="statistic")
        models.append(d.assign(**head))
    keys = ["model", "method", "kind", "replacement"]
    for key, g in t.groupby(keys, sort=False):
        if not {order_a, order_b} <= set(g["order"]):
            continue
        g = g[g["order"].isin([order_a, order_b])].rename(columns={"order": "side", "model": "_model"})
        g = pd.concat([g[g["side"] == order_a], g[g["side"] == order_b]])
        d = frame_differences(g, stats, model="side", **bootstrap).drop(columns="statistic")
        orders.append(d.rename(columns={"model_a": "order_a", "model_b": "order_b"}).assign(**dict(zip(keys, key))))

    def frame_of(parts, lead, cols):
        df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)
        return df[lead + [c for c in df.columns if c not in lead]]

    return AucComparison(
        means=frame_of(means, AUC_KEYS + ["model"], AUC_KEYS + ["model", "frames", "mean_auc", "ci_low", "ci_high"]),
        models=frame_of(models, AUC_KEYS, AUC_KEYS + DIFFERENCE_COLUMNS[:2] + DIFFERENCE_COLUMNS[3:]),
        orders=frame_of(orders, keys, keys + ["order_a", "order_b"] + DIFFERENCE_COLUMNS[3:]))
