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
is three times the Politis-White length (less bias, fewer blocks), and the interval is a
t interval studentized by the bootstrap standard error, estimate +- t * sqrt(k / (k - 1)) * se
with k the number of blocks and k - 1 degrees of freedom (the t quantile answers the noise of a
variance estimated from few blocks; a percentile interval cannot reach past the most extreme
resample, which is what leaves it short on a few frames). ``expand=False`` and a fixed
``block`` give the plain percentile interval.

Even so, a handful of correlated frames cannot give an interval that holds its level. An
interval is given only from :data:`MIN_INTERVAL_FRAMES` frames on, the smallest series length
from which the interval of the mean of an AR(1) series (phi 0.5) covers the true mean at least
:data:`COVERAGE_TARGET` of the time in the simulation of :func:`interval_coverage`
(``benchmarks/interval_coverage.py``); on fewer frames the bounds are NaN, the interval's
``note`` says :data:`TOO_FEW_FRAMES`, and there is no significance verdict.

A paired difference takes its automatic block from the per-frame series of the difference
itself (its jackknife pseudo-values, :func:`influence_values`), not from the two sides: what
both sides share (a slowly changing difficulty of the frames) cancels in the difference and
must not lengthen its blocks.

Statistics are recomputed on resampled rows, not averaged per frame, so that ratios of means
(mean share / mean area) and entropies come out right. A statistic takes the resampled arrays
with a leading resample axis, ``(B, n)`` or ``(B, n, ...)``, and returns ``(B,)``; the estimate
is the same statistic on the original arrays as a batch of one.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from avo_xai.errors import AvoXaiError

Statistic = Callable[..., np.ndarray]  # (B, n, ...) arrays -> (B,)

N_BOOT = 2000
LEVEL = 0.95
#: the automatic block is this many times the Politis-White length
BLOCK_FACTOR = 3
#: the coverage an interval must reach in the AR(1) simulation to be given at all
COVERAGE_TARGET = 0.93
#: the fewest frames an interval is given from: the smallest series length from which the
#: simulation of :func:`interval_coverage` (AR(1), phi 0.5) covers at least COVERAGE_TARGET at
#: every length; see benchmarks/results/interval_coverage.txt
MIN_INTERVAL_FRAMES = 9
#: the note of an interval on fewer frames, in the tables and the reports
TOO_FEW_FRAMES = "too few frames for an interval"
#: the note of an interval whose statistic is undefined on every resample
UNDEFINED = "no interval: the statistic is undefined on the resampled frames"
# index and gathered arrays of one chunk stay below this many elements, so that a long sequence
# (thousands of frames) bootstraps in bounded memory
_CHUNK_ELEMENTS = 1 << 21


@dataclass(frozen=True)
class Interval:
    """A statistic's estimate and its bootstrap interval at ``level``. NaN bounds: no interval,
    ``note`` says why (:data:`TOO_FEW_FRAMES` or :data:`UNDEFINED`)."""

    estimate: float
    low: float
    high: float
    level: float = LEVEL
    block: int = 1
    n_boot: int = N_BOOT
    frames: int = 0
    note: str = ""

    @property
    def defined(self) -> bool:
        """Both bounds are numbers."""
        return bool(math.isfinite(self.low) and math.isfinite(self.high))

    @property
    def holds_zero(self) -> bool:
        """The interval contains 0 (False for an undefined interval)."""
        return bool(self.low <= 0.0 <= self.high)

    @property
    def significant(self) -> bool:
        """The interval excludes 0: for a difference, the two sides differ at ``level`` (False
        for an undefined interval, which claims nothing: see :attr:`verdict`)."""
        return bool(self.low > 0.0 or self.high < 0.0)

    @property
    def verdict(self) -> str:
        """The verdict on 0: "significant", "no significant difference", or the note of an
        undefined interval (which claims neither)."""
        if not self.defined:
            return self.note or UNDEFINED
        return "significant" if self.significant else "no significant difference"

    def describe(self, digits: int = 3) -> str:
        """``-0.12 [95 % CI -0.3, 0.05]``, the form the reports use; ``-0.12 (too few frames for
        an interval)`` where there is none."""
        if not self.defined:
            return f"{self.estimate:.{digits}g} ({self.note or UNDEFINED})"
        return (f"{self.estimate:.{digits}g} [{100 * self.level:g} % CI {self.low:.{digits}g}, "
                f"{self.high:.{digits}g}]")


def row_note(row) -> str:
    """Why a table row (ci_low, ci_high, and note or frames where it has them) has no interval;
    empty where it has one. A row of a folder written before the note column: too few frames
    where its frame count is below the minimum or unknown."""
    low, high = row.get("ci_low", math.nan), row.get("ci_high", math.nan)
    if pd.notna(low) and pd.notna(high):
        return ""
    note = row.get("note", "")
    if isinstance(note, str) and note.strip():
        return note.strip()
    frames = row.get("frames", math.nan)
    return UNDEFINED if pd.notna(frames) and float(frames) >= MIN_INTERVAL_FRAMES else TOO_FEW_FRAMES


def describe_bounds(estimate: float, low: float, high: float, unit: str = "", digits: int = 3,
                    level: float = LEVEL, note: str = "") -> str:
    """``0.0134 m [95 % CI 0.011, 0.016]``, or ``0.0134 m (too few frames for an interval)``
    where a bound is NaN (``note``: why, default :data:`TOO_FEW_FRAMES`): the one form every
    printed interval takes."""
    est = "n/a" if pd.isna(estimate) else f"{float(estimate):.{digits}g}{unit}"
    if pd.notna(low) and pd.notna(high):
        return f"{est} [{100 * level:g} % CI {float(low):.{digits}g}, {float(high):.{digits}g}]"
    return f"{est} ({note or TOO_FEW_FRAMES})"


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
    from arch.bootstrap import optimal_block_length  # a slow import: only where a block is estimated

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        b = float(optimal_block_length(x)["circular"].iloc[0])
    return int(max(1, math.ceil(b))) if math.isfinite(b) else 1


def influence_values(statistic: Statistic, *arrays) -> np.ndarray:
    """The per-frame series a statistic averages: its jackknife pseudo-values
    ``n * T(all) - (n - 1) * T(all but frame i)``, frames in order (for a mean, the values
    themselves; for a paired difference of means, the per-frame differences). NaN where leaving
    the frame out makes the statistic undefined."""
    arrays = _as_arrays(arrays)
    n = len(arrays[0])
    whole = float(np.asarray(statistic(*[a[None] for a in arrays]), dtype=float).reshape(-1)[0])
    if n < 2:
        return np.full(n, whole)
    keep = np.arange(n - 1)
    width = max(int(np.prod(a.shape[1:], dtype=int)) for a in arrays)
    step = max(1, _CHUNK_ELEMENTS // (n * width))
    out = []
    for s in range(0, n, step):
        left_out = np.arange(s, min(n, s + step))[:, None]
        idx = keep[None, :] + (keep[None, :] >= left_out)  # row i: every frame but i, in order
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append(np.asarray(statistic(*[a[idx] for a in arrays]), dtype=float).reshape(-1))
    return n * whole - (n - 1) * np.concatenate(out)


def default_block(*arrays, statistic: Statistic | None = None) -> int:
    """The automatic block of :func:`block_bootstrap`: BLOCK_FACTOR times the Politis-White
    length, at most a third of the frames so that at least three blocks remain. Without
    ``statistic``, the longest length over every column of the arrays (the slowest-varying
    input sets how far apart frames must be to count as independent); with it, the length of
    the statistic's own per-frame series (:func:`influence_values`), which is what a paired
    difference needs: a component both sides share cancels there."""
    arrays = _as_arrays(arrays)
    n = len(arrays[0])
    pw = 1
    if statistic is not None:
        pw = auto_block_length(influence_values(statistic, *arrays))
    else:
        for a in arrays:
            if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
                continue
            for col in a.reshape(n, -1).T:
                pw = max(pw, auto_block_length(col.astype(float)))
    return int(max(1, min(BLOCK_FACTOR * pw, n // 3)))


# -- resampling -----------------------------------------------------------------------------------
def block_indices(n: int, block: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """``(n_boot, n)`` frame indices of circular-block resamples: blocks of ``block``
    consecutive frames from uniform starts, wrapping past the last frame to the first, cut to
    ``n``. Drawn as one array (no loop over resamples), so that a coverage simulation of
    thousands of intervals stays fast."""
    count = -(-n // block)
    starts = rng.integers(0, n, size=(n_boot, count))
    return ((starts[:, :, None] + np.arange(block)) % n).reshape(n_boot, count * block)[:, :n]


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


def _t_factor(level: float, blocks: float) -> float:
    """sqrt(k / (k - 1)) times the t quantile of ``level`` (two-sided) with k - 1 degrees of
    freedom, k blocks: how many bootstrap standard errors the interval reaches either side."""
    from scipy.special import stdtrit  # scipy.stats would cost a much slower import

    df = blocks - 1.0
    return float(math.sqrt(blocks / df) * stdtrit(df, 0.5 + 0.5 * level))


def block_bootstrap(statistic: Statistic, *arrays, block: int | None = None, n_boot: int = N_BOOT,
                    level: float = LEVEL, seed: int = 0, expand: bool = True,
                    min_frames: int = MIN_INTERVAL_FRAMES, block_statistic: Statistic | None = None) -> Interval:
    """Estimate and interval of ``statistic`` over frames (the first axis of every array) by
    the circular block bootstrap; ``block=None`` picks the length from the data
    (:func:`default_block`, from the per-frame series of ``block_statistic`` where given).
    ``expand``: the t interval studentized by the bootstrap standard error (see the module);
    False: the plain percentile interval. On fewer than ``min_frames`` frames, or fewer than
    two blocks, the bounds are NaN and the note says :data:`TOO_FEW_FRAMES`; resamples where
    the statistic is undefined (NaN, e.g. no frame with moving objects drawn) are left out.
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
        block = default_block(*arrays, statistic=block_statistic)
    elif not 1 <= int(block) <= n:
        raise AvoXaiError(f"block length {block} is outside 1..{n} (the number of frames); give a shorter block")
    block, n_boot = int(block), int(n_boot)
    blocks = n / block
    if n < min_frames or blocks < 2:
        return Interval(estimate, math.nan, math.nan, level, block, n_boot, n, TOO_FEW_FRAMES)
    idx = block_indices(n, block, n_boot, np.random.default_rng(seed))
    width = max(int(np.prod(a.shape[1:], dtype=int)) for a in arrays)
    step = max(1, _CHUNK_ELEMENTS // (n * width))
    values = np.concatenate([np.asarray(statistic(*[a[idx[s: s + step]] for a in arrays]), dtype=float).reshape(-1)
                             for s in range(0, n_boot, step)])
    values = values[np.isfinite(values)]
    if len(values) < 2 or not math.isfinite(estimate):
        return Interval(estimate, math.nan, math.nan, level, block, n_boot, n, UNDEFINED)
    if expand:
        reach = _t_factor(level, blocks) * float(values.std(ddof=1))
        low, high = estimate - reach, estimate + reach
    else:
        low, high = np.quantile(values, [0.5 * (1.0 - level), 0.5 * (1.0 + level)])
    return Interval(estimate, float(low), float(high), level, block, n_boot, n)


def paired_difference(statistic: Statistic, a_arrays: Sequence, b_arrays: Sequence, block: int | None = None,
                      n_boot: int = N_BOOT, level: float = LEVEL, seed: int = 0, expand: bool = True,
                      min_frames: int = MIN_INTERVAL_FRAMES) -> Interval:
    """``statistic(a) - statistic(b)`` with its interval, both sides resampled with the SAME
    frame blocks (row k of every array is one frame): the frame-to-frame difficulty both models
    share cancels, so the interval is that of the difference, not of two separate means. The
    automatic block is that of the difference's own per-frame series, not of the sides."""
    a_arrays, b_arrays = list(a_arrays), list(b_arrays)
    k = len(a_arrays)
    if k == 0 or len(b_arrays) != k:
        raise AvoXaiError(f"paired_difference got {k} arrays for one side and {len(b_arrays)} for the other; "
                          "give the same per-frame arrays for both")

    def diff(*xs):
        return np.asarray(statistic(*xs[:k]), dtype=float) - np.asarray(statistic(*xs[k:]), dtype=float)

    return block_bootstrap(diff, *a_arrays, *b_arrays, block=block, n_boot=n_boot, level=level, seed=seed,
                           expand=expand, min_frames=min_frames, block_statistic=diff)


# -- coverage by simulation -----------------------------------------------------------------------
@dataclass(frozen=True)
class Coverage:
    """How often the interval of the mean held the true mean in :func:`interval_coverage`."""

    frames: int
    phi: float
    replications: int
    coverage: float
    mean_width: float
    mean_block: float

    @property
    def standard_error(self) -> float:
        """The Monte-Carlo standard error of ``coverage``."""
        return math.sqrt(max(self.coverage * (1.0 - self.coverage), 1e-12) / self.replications)


def ar1_series(count: int, n: int, phi: float, rng: np.random.Generator) -> np.ndarray:
    """``(count, n)`` stationary AR(1) series with mean 0 and unit innovations: x_0 drawn from
    the stationary distribution, x_t = phi x_(t-1) + e_t."""
    if not -1.0 < phi < 1.0:
        raise AvoXaiError(f"phi {phi} is not in (-1, 1); give a stationary AR(1) coefficient, e.g. 0.5")
    e = rng.standard_normal((count, n))
    x = np.empty((count, n))
    x[:, 0] = e[:, 0] / math.sqrt(1.0 - phi * phi)
    for t in range(1, n):
        x[:, t] = phi * x[:, t - 1] + e[:, t]
    return x


def interval_coverage(frames: int, phi: float = 0.5, replications: int = 1000, seed: int = 0,
                      **bootstrap) -> Coverage:
    """The share of ``replications`` AR(1) series (``phi``, mean 0) of ``frames`` values whose
    interval of the mean, as :func:`block_bootstrap` makes it (``bootstrap``: its arguments),
    holds 0; an interval it does not give counts as a miss. The minimum frame count does not
    apply here: this is how it is measured. Seeded: the same arguments give the same result."""
    if int(frames) < 2 or int(replications) < 1:
        raise AvoXaiError(f"interval_coverage needs at least 2 frames and 1 replication (got {frames}, "
                          f"{replications})")
    rng = np.random.default_rng([seed, int(frames)])
    series = ar1_series(int(replications), int(frames), phi, rng)
    bootstrap = {"min_frames": 1, **bootstrap}
    ivs = [block_bootstrap(mean, x, seed=seed + k, **bootstrap) for k, x in enumerate(series)]
    hits = [iv.low <= 0.0 <= iv.high for iv in ivs]
    widths = [iv.high - iv.low for iv in ivs if iv.defined]
    return Coverage(int(frames), float(phi), int(replications), float(np.mean(hits)),
                    float(np.mean(widths)) if widths else math.nan, float(np.mean([iv.block for iv in ivs])))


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
    """A statistic of a per-frame table: ``fn`` gets the listed columns (frames in order).
    ``over``: one of the columns whose nonzero frames are the ones the statistic is over (a
    ratio of means over the frames with moving objects), so that only those count towards
    :data:`MIN_INTERVAL_FRAMES`; None: every frame."""

    columns: tuple[str, ...]
    fn: Statistic
    over: str | None = None

    def support(self, arrays: Sequence[np.ndarray]) -> int:
        """The number of frames the statistic is over, of ``arrays`` (the columns in order)."""
        if self.over is None:
            return len(arrays[0])
        return int(np.count_nonzero(np.asarray(arrays[self.columns.index(self.over)])))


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


MODEL_INTERVAL_COLUMNS = ["statistic", "frames", "estimate", "ci_low", "ci_high", "block", "note"]


def model_intervals(table: pd.DataFrame, statistics: dict[str, FrameStatistic], model: str = "model",
                    frame: str = "frame", **bootstrap) -> pd.DataFrame:
    """Per model and statistic: frames, estimate, ci_low, ci_high, block and note (empty, or
    why the bounds are NaN: :data:`TOO_FEW_FRAMES` below :data:`MIN_INTERVAL_FRAMES`)."""
    _check_columns(table, {model, frame, *(c for s in statistics.values() for c in s.columns)})
    rows = []
    for name, g in table.groupby(model, sort=False):
        for stat_name, stat in statistics.items():
            r = _frame_rows(g, stat, frame)
            iv = _interval_or_nan(stat, [r[c].to_numpy() for c in stat.columns], None, bootstrap)
            rows.append({model: name, "statistic": stat_name, "frames": iv.frames, "estimate": iv.estimate,
                         "ci_low": iv.low, "ci_high": iv.high, "block": iv.block, "note": iv.note})
    return pd.DataFrame(rows, columns=[model, *MODEL_INTERVAL_COLUMNS])


def _interval_or_nan(stat: FrameStatistic, a, b, bootstrap) -> Interval:
    """The interval, or an undefined one when no frame is left; too few frames where the
    statistic is over fewer than the minimum (its ``over`` column)."""
    if len(a[0]) == 0:
        return Interval(math.nan, math.nan, math.nan, bootstrap.get("level", LEVEL), 1,
                        bootstrap.get("n_boot", N_BOOT), 0, TOO_FEW_FRAMES)
    support = stat.support(a) if b is None else min(stat.support(a), stat.support(b))
    if support < bootstrap.get("min_frames", MIN_INTERVAL_FRAMES):
        bootstrap = {**bootstrap, "min_frames": len(a[0]) + 1}
    if b is None:
        return block_bootstrap(stat.fn, *a, **bootstrap)
    return paired_difference(stat.fn, a, b, **bootstrap)


DIFFERENCE_COLUMNS = ["model_a", "model_b", "statistic", "frames", "difference", "ci_low", "ci_high", "level",
                      "block", "significant", "note"]


def frame_differences(table: pd.DataFrame, statistics: dict[str, FrameStatistic], model: str = "model",
                      frame: str = "frame", **bootstrap) -> pd.DataFrame:
    """Paired differences (model_a minus model_b) of every statistic between every pair of
    models, in the table's model order, over the frames both models have; one row each with
    DIFFERENCE_COLUMNS. ``bootstrap``: block, n_boot, level, seed of :func:`block_bootstrap`.
    Where there is no interval (fewer than :data:`MIN_INTERVAL_FRAMES` frames) the bounds are
    NaN, ``significant`` is empty (None: no claim either way) and ``note`` says why."""
    _check_columns(table, {model, frame, *(c for s in statistics.values() for c in s.columns)})
    groups = dict(list(table.groupby(model, sort=False)))
    rows = []
    for a, b in itertools.combinations(groups, 2):
        for stat_name, stat in statistics.items():
            ra, rb = _frame_rows(groups[a], stat, frame), _frame_rows(groups[b], stat, frame)
            both = ra.merge(rb, on=frame, suffixes=("_a", "_b"))
            iv = _interval_or_nan(stat, [both[f"{c}_a"].to_numpy() for c in stat.columns],
                                  [both[f"{c}_b"].to_numpy() for c in stat.columns], bootstrap)
            rows.append({"model_a": a, "model_b": b, "statistic": stat_name, "frames": iv.frames,
                         "difference": iv.estimate, "ci_low": iv.low, "ci_high": iv.high, "level": iv.level,
                         "block": iv.block, "significant": iv.significant if iv.defined else None,
                         "note": iv.note})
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
