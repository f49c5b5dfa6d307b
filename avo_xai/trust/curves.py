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
from functools import lru_cache

import numpy as np
import pandas as pd
import torch
from scipy.integrate import trapezoid

from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.trust._imputation_pool import solve_fills
from avo_xai.trust.road import RoadFills, _impute, _one_blas_thread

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

@lru_cache(maxsize=8)
def _patch_labels(height: int, width: int, patch: int) -> np.ndarray:
    """(2, H, W) patch index of every pixel (read-only: shared by every mask of the grid)."""
    r = np.arange(height)[:, None] // patch
    c = np.arange(width)[None, :] // patch
    one = r * -(-width // patch) + c
    labels = np.stack([one, one + -(-height // patch) * -(-width // patch)])
    labels.flags.writeable = False
    return labels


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
        return _patch_labels(self.height, self.width, self.patch).copy()

    def relevance(self, attr: np.ndarray, by: str = "signed") -> np.ndarray:
        """(n,) relevance of each patch of a (2, 3, H, W) attribution: the sum of the attribution
        (``signed``: what IG's completeness is about) or of its magnitude (``abs``: unsigned maps)."""
        per_pixel = attr.sum(1) if by == "signed" else np.abs(attr).sum(1)
        return np.bincount(_patch_labels(self.height, self.width, self.patch).ravel(), weights=per_pixel.ravel().astype(np.float64), minlength=self.n)

    def mask(self, chosen: np.ndarray) -> np.ndarray:
        """(2, H, W) True on the pixels of the patches ``chosen``."""
        selected = np.zeros(self.n, bool)
        selected[np.asarray(chosen, dtype=np.int64)] = True
        return selected[_patch_labels(self.height, self.width, self.patch)]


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


# -- the pairs of a frame's curves, batched --------------------------------------------------------

class _PairQueue:
    """The perturbed pairs of a frame's curves, evaluated ``batch`` at a time whatever curve they
    belong to. A pair that is a function of its mask alone (plain replacement, or nothing removed)
    is keyed by the mask and evaluated once: the ends of every curve, deletion in one order and
    insertion in the reverse one, and the random orders of every method are the same pairs."""

    def __init__(self, forward: PairForward, shape: tuple[int, ...], batch: int) -> None:
        self.forward, self.batch = forward, batch
        self.prev = np.empty((batch, *shape[1:]), np.float32)
        self.cur = np.empty((batch, *shape[1:]), np.float32)
        self.pending: list[int] = []  # slots of the buffered pairs, in buffer order
        self.values: list[float] = []
        self.keys: dict[bytes, int] = {}

    def keyed(self, key: bytes, make: Callable[[], np.ndarray]) -> int:
        """The slot of the pair with this key, queueing ``make()`` (2, 3, H, W) if it is new."""
        slot = self.keys.get(key)
        if slot is None:
            slot = self.keys[key] = self.add(make())
        return slot

    def add(self, pair: np.ndarray) -> int:
        """Queue a (2, 3, H, W) pair; its value will be in ``values[slot]`` after :meth:`flush`."""
        slot = len(self.values)
        self.values.append(float("nan"))
        k = len(self.pending)
        self.prev[k], self.cur[k] = pair[0], pair[1]
        self.pending.append(slot)
        if len(self.pending) == self.batch:
            self.flush()
        return slot

    def flush(self) -> None:
        k = len(self.pending)
        if not k:
            return
        for slot, v in zip(self.pending, evaluate_pairs(self.forward, self.prev[:k], self.cur[:k], self.batch)):
            self.values[slot] = float(v)
        self.pending = []


@dataclass
class _CurveRun:
    """One curve of one ordering: what it needs and, once queued, the slot of each point (-1:
    undefined)."""

    kind: str
    replacement: str
    ordering: np.ndarray
    seed: tuple  # ROAD's noise: (seed, kind index, replacement index, order index, run)
    slots: np.ndarray | None = None


def _mask_key(removed: np.ndarray) -> bytes:
    return np.packbits(removed).tobytes()


def _queue_plain(queue: _PairQueue, x: np.ndarray, b: np.ndarray, grid: PatchGrid, run: _CurveRun,
                 counts: np.ndarray) -> None:
    slots = np.empty(len(counts), np.int64)
    for p, c in enumerate(counts):
        removed = _removed(grid, run.ordering, c, run.kind)
        slots[p] = queue.keyed(_mask_key(removed), lambda removed=removed: np.where(removed[:, None], b, x))
    run.slots = slots


def _imputed_points(grid: PatchGrid, run: _CurveRun, counts: np.ndarray):
    """(point, removed) of the points of a ROAD run that impute something, in order."""
    for p, c in enumerate(counts):
        removed = _removed(grid, run.ordering, c, run.kind)
        if removed.any() and (~removed).any():
            yield p, removed


def _queue_road(queue: _PairQueue, x: np.ndarray, b: np.ndarray, grid: PatchGrid, run: _CurveRun, counts: np.ndarray,
                sigma: float, fills: RoadFills, done: Callable[[], None]) -> None:
    """ROAD's points of one run: the noise is drawn from the run's own generator point after
    point, as if the run were imputed alone."""
    rng = np.random.default_rng(list(run.seed))
    slots = np.full(len(counts), -1, np.int64)
    for p, c in enumerate(counts):
        removed = _removed(grid, run.ordering, c, run.kind)
        if not (~removed).any():  # nothing left to impute from: undefined
            continue
        if not removed.any():  # nothing imputed, no noise drawn: the pair x itself
            slots[p] = queue.keyed(_mask_key(removed), lambda: x)
            continue
        pair = np.stack([_impute(x[i], removed[i], sigma, rng, b[i], lambda r, i=i: fills(i, r)) for i in range(2)])
        slots[p] = queue.add(pair)
        done()
    run.slots = slots


#: ``(done, total)``: ROAD pairs of the frame imputed so far, of all it imputes.
ImputationProgress = Callable[[int, int], None]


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
    (NaN: ROAD deletion stops at the last point below 100%, ROAD insertion starts above 0%).
    ``batch``: pairs a forward call. :func:`faithfulness_of_maps` does several maps of the frame
    at once."""
    return faithfulness_of_maps(forward, prev, cur, base_prev, base_cur, {"": (attr_prev, attr_cur, by)}, frame,
                                patch=patch, steps=steps, kinds=kinds, orders=orders, replacements=replacements,
                                n_random=n_random, sigma=sigma, seed=seed, batch=batch)[""]


def faithfulness_of_maps(forward: PairForward, prev, cur, base_prev, base_cur,
                         maps: Mapping[str, tuple], frame: int = 0, *, patch: int = 8, steps: int = 20,
                         kinds: Sequence[str] = KINDS, orders: Sequence[str] = ORDERS,
                         replacements: Sequence[str] = REPLACEMENTS, n_random: int = 5, sigma: float = 0.01,
                         seed: int = 0, batch: int = 32, on_imputation: ImputationProgress | None = None,
                         workers: int | None = None) -> dict[str, FaithfulnessCurves]:
    """:func:`faithfulness_of_frame` of several maps of one frame (name -> (attr_prev, attr_cur,
    by)), each exactly as if computed alone, at a fraction of the forwards: the random orders do
    not depend on the map, so their curves are computed once for all; every distinct plain pair
    is evaluated once (deletion in one order is insertion in the reverse order); the pairs of all
    curves go through ``forward`` ``batch`` at a time, and ROAD's masks are solved once per frame.
    ``on_imputation(done, total)`` follows ROAD's imputation (the costly part), which ``workers``
    processes solve ahead of the curves (None: one a core; 1: inline); the curves do not depend
    on it."""
    names = ("prev", "cur", "base_prev", "base_cur")
    images = [_as_image(a, n) for a, n in zip((prev, cur, base_prev, base_cur), names)]
    x, b = np.stack(images[:2]), np.stack(images[2:4])
    attrs, ranking = {}, {}
    for name, (attr_prev, attr_cur, by) in maps.items():
        arrays = [*images, _as_image(attr_prev, "attr_prev"), _as_image(attr_cur, "attr_cur")]
        if len({a.shape for a in arrays}) != 1:
            shapes = ", ".join(f"{n} {a.shape}" for n, a in zip((*names, "attr_prev", "attr_cur"), arrays))
            raise AvoXaiError(f"images, baselines and attributions differ in shape ({shapes}); pass all six at the "
                              "model's input size")
        attrs[name] = np.stack(arrays[4:])
        if not np.all(np.isfinite(attrs[name])):
            raise NumericalError(f"the attribution of frame {frame} holds NaN or infinity; recompute it")
        ranking[name] = by
    if patch < 1 or steps < 0 or n_random < 1 or sigma < 0 or batch < 1:
        raise AvoXaiError(f"patch ({patch}), n_random ({n_random}) and batch ({batch}) must be >= 1 and steps "
                          f"({steps}) and sigma ({sigma}) >= 0")
    kinds, orders = _check_names(kinds, KINDS, "curve kind"), _check_names(orders, ORDERS, "patch order")
    replacements = _check_names(replacements, REPLACEMENTS, "replacement")
    ranking = {name: _check_names([by], RANKINGS, "ranking")[0] for name, by in ranking.items()}
    if not attrs:
        return {}

    grid = PatchGrid(x.shape[2], x.shape[3], patch)
    counts = np.unique(np.rint(np.linspace(0, grid.n, steps + 2)).astype(np.int64))
    perm_rng = np.random.default_rng(seed)  # the same permutations for every map
    randoms = [patch_order(np.zeros(grid.n), "random", perm_rng) for _ in range(n_random)] if "random" in orders else []
    orderings = {name: {o: randoms if o == "random" else [patch_order(grid.relevance(attr, ranking[name]), o)]
                        for o in orders} for name, attr in attrs.items()}
    f_input, f_baseline = evaluate_pairs(forward, np.stack([x[0], b[0]]), np.stack([x[1], b[1]]), batch)

    # every curve of every map as runs, one per ordering; the random ones shared
    runs: dict[str, dict[CurveKey, list[_CurveRun]]] = {name: {} for name in attrs}
    shared: dict[CurveKey, list[_CurveRun]] = {}
    for ki, kind in enumerate(kinds):
        for ri, replacement in enumerate(replacements):
            for oi, order in enumerate(orders):
                key = (kind, order, replacement)
                for name in attrs:
                    if order == "random" and key in shared:
                        runs[name][key] = shared[key]
                        continue
                    runs[name][key] = [_CurveRun(kind, replacement, ordering, (seed, ki, ri, oi, j))
                                       for j, ordering in enumerate(orderings[name][order])]
                    if order == "random":
                        shared[key] = runs[name][key]
    distinct = list({id(r): r for by_key in runs.values() for rs in by_key.values() for r in rs}.values())

    queue = _PairQueue(forward, x.shape, batch)
    for run in distinct:
        if run.replacement == "plain":
            _queue_plain(queue, x, b, grid, run, counts)
    road = [run for run in distinct if run.replacement == "road"]
    if road:  # count the masks first, so that a repeated one is solved once
        points = [(run, removed) for run in road for _, removed in _imputed_points(grid, run, counts)]
        keys = [RoadFills.key(i, removed[i]) for _, removed in points for i in range(2)]
        solved = solve_fills(x, patch, list(dict.fromkeys(keys)), workers)  # in the order of first use
        fills = RoadFills(Counter(keys), solved)
        total, done = len(points), [0]

        def tick() -> None:
            done[0] += 1
            if on_imputation is not None:
                on_imputation(done[0], total)

        if on_imputation is not None:
            on_imputation(0, total)
        try:
            with _one_blas_thread():  # once for all solves (numpy's BLAS only; the forwards are torch's)
                for run in road:
                    _queue_road(queue, x, b, grid, run, counts, sigma, fills, tick)
        finally:
            solved.close()  # the workers end here, also when a forward fails
    queue.flush()

    values = np.append(np.asarray(queue.values, np.float64), np.nan)  # slot -1: undefined
    out = {}
    for name in attrs:
        curves, spread = {}, {}
        for key, rs in runs[name].items():
            values_of = np.stack([values[r.slots] for r in rs])
            curves[key] = values_of.mean(0)
            if key[1] == "random":
                spread[key] = values_of.std(0)
        out[name] = FaithfulnessCurves(frame=frame, fractions=counts / grid.n, counts=counts, curves=curves,
                                       f_input=float(f_input), f_baseline=float(f_baseline), n_patches=grid.n,
                                       patch=patch, by=ranking[name], random_std=spread)
    return out
