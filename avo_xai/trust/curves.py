"""Deletion and insertion curves of a saliency map for a regression target of an image pair.

A map is faithful when the pixels it calls relevant are the ones the model's output depends on.
Square patches of *both* images, ranked together most relevant first (``morf``), least relevant
first (``lerf``) or at random (the reference a map must beat), are replaced by the baseline
(``plain``) or filled by ROAD's noisy linear imputation (``road``, :mod:`avo_xai.trust.road`), and
the target F(prev, cur) (a scalar such as the translation norm of one step from a fixed
recurrent state) is read along the way. Regression outputs have no class probability to fall to
zero, so curves are read relative to the two values every curve joins: F(x) of the input pair
and F(b) of the baseline pair; their normalised areas compare across frames, models and methods.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from scipy.integrate import trapezoid

from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.trust.road import RoadFills, _anchored_fill, _impute

#: ``(prev, cur) -> F``: (B, 3, H, W) images in [0, 1] each -> (B,) target values, e.g. an
#: :class:`~avo_xai.attribution.explained.ExplainedFunction` of one frame.
PairForward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
#: (kind, order, replacement), e.g. ("deletion", "morf", "plain").
CurveKey = tuple[str, str, str]

KINDS = ("deletion", "insertion")
ORDERS = ("morf", "lerf", "random")
REPLACEMENTS = ("plain", "road")
RANKINGS = ("signed", "abs")


# -- evaluating a pair forward ----------------------------------------------------------------

def evaluate_pairs(forward: PairForward, prev: np.ndarray, cur: np.ndarray, batch: int = 16) -> np.ndarray:
    """F of N pairs ((N, 3, H, W) each), ``batch`` pairs a call, without gradients: (N,) float64."""
    out = []
    with torch.no_grad():
        for k in range(0, len(prev), batch):
            p = torch.as_tensor(prev[k:k + batch], dtype=torch.float32)
            c = torch.as_tensor(cur[k:k + batch], dtype=torch.float32)
            f = forward(p, c)
            if not isinstance(f, torch.Tensor) or f.shape != (len(p),):
                shape = tuple(f.shape) if isinstance(f, torch.Tensor) else type(f).__name__
                raise AvoXaiError(f"the pair forward must return one value per pair, shape ({len(p)},), not "
                                  f"{shape}; select the target inside the forward")
            out.append(f.detach().cpu().double().numpy())
    values = np.concatenate(out) if out else np.zeros(0)
    if not np.all(np.isfinite(values)):
        raise NumericalError("the pair forward returned NaN or infinity on a perturbed pair; check the model "
                             "and that images are in [0, 1]")
    return values


# -- patches -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class PatchGrid:
    """Square patches of ``patch`` px tiling both images of a pair (edge patches may be smaller).

    Patch ``k`` is (image ``k // per_image``, row block, column block), so one ranking covers the
    patches of both frames: a map may say that frame t-1 matters more than frame t."""

    height: int
    width: int
    patch: int

    @property
    def rows(self) -> int:
        return -(-self.height // self.patch)

    @property
    def cols(self) -> int:
        return -(-self.width // self.patch)

    @property
    def per_image(self) -> int:
        return self.rows * self.cols

    @property
    def n(self) -> int:
        return 2 * self.per_image

    def labels(self) -> np.ndarray:
        """(2, H, W) index of the patch of every pixel of the pair."""
        r = np.arange(self.height)[:, None] // self.patch
        c = np.arange(self.width)[None, :] // self.patch
        one = r * self.cols + c
        return np.stack([one, one + self.per_image])

    def relevance(self, attr: np.ndarray, by: str = "signed") -> np.ndarray:
        """(n,) relevance of each patch of a (2, 3, H, W) attribution: the sum of the attribution
        (``signed``: what IG's completeness is about) or of its magnitude (``abs``: unsigned maps)."""
        per_pixel = attr.sum(1) if by == "signed" else np.abs(attr).sum(1)
        return np.bincount(self.labels().ravel(), weights=per_pixel.ravel().astype(np.float64), minlength=self.n)

    def mask(self, chosen: np.ndarray) -> np.ndarray:
        """(2, H, W) True on the pixels of the patches ``chosen``."""
        selected = np.zeros(self.n, bool)
        selected[np.asarray(chosen, dtype=np.int64)] = True
        return selected[self.labels()]


def patch_order(relevance: np.ndarray, order: str, rng: np.random.Generator | None = None) -> np.ndarray:
    """Patch indices in the order they are changed: most relevant first (``morf``), least
    relevant first (``lerf``; ties in index order for both) or a permutation drawn from ``rng``."""
    if order == "morf":
        return np.argsort(-relevance, kind="stable")
    if order == "lerf":
        return np.argsort(relevance, kind="stable")
    if order == "random":
        return (rng if rng is not None else np.random.default_rng(0)).permutation(len(relevance))
    raise AvoXaiError(f"unknown patch order {order!r}; choose one of {', '.join(ORDERS)}")


# -- curves ------------------------------------------------------------------------------------

@dataclass
class FaithfulnessCurves:
    """Deletion / insertion curves of one frame's attribution.

    ``curves[(kind, order, replacement)]`` holds raw F at ``fractions`` (the share of patches
    changed, ``counts`` of ``n_patches``); a random-order curve is the mean over seeded
    permutations (``random_std``: their spread). Plain curves join F(x) and F(b) at their ends.
    ROAD curves are NaN where nothing is left to impute from: at 100% removed for deletion and
    0% inserted for insertion."""

    frame: int
    fractions: np.ndarray
    counts: np.ndarray
    curves: dict[CurveKey, np.ndarray]
    f_input: float
    f_baseline: float
    n_patches: int
    patch: int = 8
    by: str = "signed"
    random_std: dict[CurveKey, np.ndarray] = field(default_factory=dict)

    def curve(self, kind: str, order: str, replacement: str = "plain") -> np.ndarray:
        """Raw F along the curve."""
        key = (kind, order, replacement)
        if key not in self.curves:
            raise AvoXaiError(f"no {kind} curve of order {order} with {replacement} replacement was computed; "
                              f"computed: {', '.join('/'.join(k) for k in self.curves)}")
        return self.curves[key]

    def normalised(self, kind: str, order: str, replacement: str = "plain") -> np.ndarray:
        """(F - F(b)) / (F(x) - F(b)): 1 at the input, 0 at the baseline; NaN throughout when the
        two coincide (the frame has nothing to explain)."""
        span = self.f_input - self.f_baseline
        raw = self.curve(kind, order, replacement)
        if abs(span) <= 1e-12 * max(1.0, abs(self.f_input), abs(self.f_baseline)):
            return np.full_like(raw, np.nan)
        return (raw - self.f_baseline) / span

    def auc(self, kind: str, order: str, replacement: str = "plain") -> float:
        """Mean of the normalised curve over the fraction of patches changed (trapezoid rule),
        over the points where it is defined: the area on [0, 1] for plain curves. Deletion: lower
        is more faithful for morf, higher for lerf; insertion the reverse."""
        y = self.normalised(kind, order, replacement)
        ok = np.isfinite(y)
        x = self.fractions[ok]
        if ok.sum() < 2 or x[-1] <= x[0]:
            return float("nan")
        return float(trapezoid(y[ok], x) / (x[-1] - x[0]))

    def auc_table(self, **labels) -> pd.DataFrame:
        """One row per curve: ``labels`` (e.g. model=, method=) as leading columns, then frame,
        kind, order, replacement, auc."""
        rows = [{**labels, "frame": self.frame, "kind": k, "order": o, "replacement": r, "auc": self.auc(k, o, r)}
                for k, o, r in self.curves]
        return pd.DataFrame(rows, columns=[*labels, "frame", "kind", "order", "replacement", "auc"])

    def curve_table(self, **labels) -> pd.DataFrame:
        """The raw curves in long form (one row per point): ``labels``, frame, kind, order,
        replacement, fraction, count, f, normalised."""
        parts = []
        for k, o, r in self.curves:
            parts.append(pd.DataFrame({**labels, "frame": self.frame, "kind": k, "order": o,
                                       "replacement": r, "fraction": self.fractions, "count": self.counts,
                                       "f": self.curves[(k, o, r)], "normalised": self.normalised(k, o, r)}))
        return pd.concat(parts, ignore_index=True)


def auc_frame(runs: Mapping[tuple[str, str], Iterable[FaithfulnessCurves]]) -> pd.DataFrame:
    """One AUC table over models and methods: ``runs[(model, method)]`` are the frames' curves;
    columns model, method, frame, kind, order, replacement, auc."""
    tables = [c.auc_table(model=model, method=method) for (model, method), curves in runs.items() for c in curves]
    if not tables:
        return pd.DataFrame(columns=["model", "method", "frame", "kind", "order", "replacement", "auc"])
    return pd.concat(tables, ignore_index=True)


def _as_image(a, name: str) -> np.ndarray:
    arr = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
    if arr.ndim == 4 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 3 or arr.shape[0] != 3:
        raise AvoXaiError(f"{name} must be a (3, H, W) image or map, not shape {arr.shape}; pass one frame")
    return arr.astype(np.float32)


def _check_names(values: Sequence[str], allowed: Sequence[str], what: str) -> tuple[str, ...]:
    values = tuple(values)
    bad = [v for v in values if v not in allowed]
    if bad or not values:
        raise AvoXaiError(f"unknown {what} {', '.join(map(repr, bad)) or '(none given)'}; choose from "
                          f"{', '.join(allowed)}")
    return values


def _removed(grid: PatchGrid, ordering: np.ndarray, count: int, kind: str) -> np.ndarray:
    """(2, H, W) pixels replaced at one curve point: the first ``count`` patches of ``ordering``
    for deletion, all the others for insertion."""
    changed = grid.mask(ordering[:count])
    return changed if kind == "deletion" else ~changed


def _perturbed_pairs(x: np.ndarray, b: np.ndarray, grid: PatchGrid, ordering: np.ndarray, counts: np.ndarray,
                     kind: str, replacement: str, sigma: float, rng: np.random.Generator,
                     fills: RoadFills | None = None):
    """The pairs (P, 2, 3, H, W) along one curve, and which points are defined (P,). ROAD's
    imputed values come from ``fills`` (shared between the curves of a frame) when given."""
    images = np.empty((len(counts), *x.shape), np.float32)
    defined = np.ones(len(counts), bool)
    for p, c in enumerate(counts):
        removed = _removed(grid, ordering, c, kind)
        if replacement == "plain":
            images[p] = np.where(removed[:, None], b, x)
        elif not (~removed).any():  # ROAD: nothing left to impute from
            defined[p] = False
            images[p] = b
        else:
            for i in range(2):
                fill = ((lambda r, i=i: fills(i, r)) if fills is not None
                        else (lambda r, i=i: _anchored_fill(x[i], r, grid.patch)))
                images[p, i] = _impute(x[i], removed[i], sigma, rng, b[i], fill)
    return images, defined


def _curve_values(forward: PairForward, x: np.ndarray, b: np.ndarray, grid: PatchGrid, ordering: np.ndarray,
                  counts: np.ndarray, kind: str, replacement: str, sigma: float, rng: np.random.Generator,
                  batch: int, fills: RoadFills | None = None) -> np.ndarray:
    images, defined = _perturbed_pairs(x, b, grid, ordering, counts, kind, replacement, sigma, rng, fills)
    values = np.full(len(counts), np.nan)
    values[defined] = evaluate_pairs(forward, images[defined, 0], images[defined, 1], batch)
    return values


def faithfulness_of_frame(forward: PairForward, prev, cur, base_prev, base_cur, attr_prev, attr_cur,
                          frame: int = 0, *, patch: int = 8, steps: int = 20, kinds: Sequence[str] = KINDS,
                          orders: Sequence[str] = ORDERS, replacements: Sequence[str] = REPLACEMENTS,
                          by: str = "signed", n_random: int = 5, sigma: float = 0.01, seed: int = 0,
                          batch: int = 16) -> FaithfulnessCurves:
    """Deletion / insertion curves of one frame's attribution of ``forward``.

    Images, baselines and attributions are (3, H, W) (arrays or tensors, images in [0, 1]).
    Deletion starts at the pair x and replaces patches in ``order`` until the baseline pair b;
    insertion starts at b and puts x's patches back. Each curve has ``steps`` points between
    both ends, evenly spaced in the number of patches changed; random orders are averaged over
    ``n_random`` permutations drawn from ``seed`` (the same ones for every kind and replacement),
    and ROAD's noise of std ``sigma`` is seeded from ``seed`` and the curve. ROAD imputes each
    image from its own known pixels; an image with none left (all its patches removed while the
    other still has some) takes the baseline, and the point where neither has any is undefined
    (NaN: ROAD deletion stops at the last point below 100%, ROAD insertion starts above 0%)."""
    names = ("prev", "cur", "base_prev", "base_cur", "attr_prev", "attr_cur")
    arrays = [_as_image(a, n) for a, n in zip((prev, cur, base_prev, base_cur, attr_prev, attr_cur), names)]
    if len({a.shape for a in arrays}) != 1:
        shapes = ", ".join(f"{n} {a.shape}" for n, a in zip(names, arrays))
        raise AvoXaiError(f"images, baselines and attributions differ in shape ({shapes}); pass all six at the "
                          "model's input size")
    x, b, attr = np.stack(arrays[:2]), np.stack(arrays[2:4]), np.stack(arrays[4:])
    if not np.all(np.isfinite(attr)):
        raise NumericalError(f"the attribution of frame {frame} holds NaN or infinity; recompute it")
    if patch < 1 or steps < 0 or n_random < 1 or sigma < 0 or batch < 1:
        raise AvoXaiError(f"patch ({patch}), n_random ({n_random}) and batch ({batch}) must be >= 1 and steps "
                          f"({steps}) and sigma ({sigma}) >= 0")
    kinds, orders = _check_names(kinds, KINDS, "curve kind"), _check_names(orders, ORDERS, "patch order")
    replacements = _check_names(replacements, REPLACEMENTS, "replacement")
    by = _check_names([by], RANKINGS, "ranking")[0]

    grid = PatchGrid(x.shape[2], x.shape[3], patch)
    relevance = grid.relevance(attr, by)
    counts = np.unique(np.rint(np.linspace(0, grid.n, steps + 2)).astype(np.int64))
    perm_rng = np.random.default_rng(seed)
    orderings = {o: ([patch_order(relevance, o, perm_rng) for _ in range(n_random)] if o == "random"
                     else [patch_order(relevance, o)]) for o in orders}
    f_input, f_baseline = evaluate_pairs(forward, np.stack([x[0], b[0]]), np.stack([x[1], b[1]]), batch)

    fills = None
    if "road" in replacements:  # count the masks first, so that a repeated one is solved once
        uses = Counter(RoadFills.key(i, removed[i]) for kind in kinds for order in orders
                       for ordering in orderings[order] for c in counts
                       for removed in [_removed(grid, ordering, c, kind)] if (~removed).any() for i in range(2))
        fills = RoadFills(x, patch, uses)

    curves, spread = {}, {}
    for ki, kind in enumerate(kinds):
        for ri, replacement in enumerate(replacements):
            for oi, order in enumerate(orders):
                runs = np.stack([_curve_values(forward, x, b, grid, ordering, counts, kind, replacement, sigma,
                                               np.random.default_rng([seed, ki, ri, oi, j]), batch, fills)
                                 for j, ordering in enumerate(orderings[order])])
                curves[(kind, order, replacement)] = runs.mean(0)
                if order == "random":
                    spread[(kind, order, replacement)] = runs.std(0)
    return FaithfulnessCurves(frame=frame, fractions=counts / grid.n, counts=counts, curves=curves,
                              f_input=float(f_input), f_baseline=float(f_baseline), n_patches=grid.n, patch=patch,
                              by=by, random_std=spread)
