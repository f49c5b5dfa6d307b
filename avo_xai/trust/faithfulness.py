"""Faithfulness of saliency maps for a regression target of an image pair.

A map is faithful when the pixels it calls relevant are the ones the model's output depends on.
The checks here perturb the pair (frames t-1, t, images in [0, 1]) and watch the target
F(prev, cur), a scalar such as the translation norm of one step from a fixed recurrent state:

- deletion and insertion curves over square patches of *both* images, ranked together, most
  relevant first (``morf``), least relevant first (``lerf``) or at random (the reference a map
  must beat), with removed pixels set to the baseline (``plain``) or filled by ROAD's noisy linear
  imputation (``road``; Rong et al., "A Consistent and Efficient Evaluation Strategy for
  Attribution Methods", ICML 2022), which hides the shape of the removed region from the model;
- their normalised areas, comparable across frames, models and methods;
- captum's infidelity and max-sensitivity with a noise scaled to the [0, 1] input range.

Regression outputs have no class probability to fall to zero, so curves are read relative to
the two values every curve joins: F(x) of the input pair and F(b) of the baseline pair.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from captum.metrics import infidelity as captum_infidelity
from captum.metrics import sensitivity_max
from scipy import ndimage, sparse
from scipy.integrate import trapezoid
from scipy.sparse.linalg import splu

from avo_xai.attribution.targets import resolve_target
from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.models.protocol import State, default_preprocess, device_of, rebuild_state, state_tensors

#: ``(prev, cur) -> F``: (B, 3, H, W) images in [0, 1] each -> (B,) target values.
PairForward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
#: ``(prev, cur) -> (attr_prev, attr_cur)``: an explanation of a PairForward, shaped like its inputs.
ExplainFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
#: (kind, order, replacement), e.g. ("deletion", "morf", "plain").
CurveKey = tuple[str, str, str]

KINDS = ("deletion", "insertion")
ORDERS = ("morf", "lerf", "random")
REPLACEMENTS = ("plain", "road")
RANKINGS = ("signed", "abs")

_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
_EIGHT = np.ones((3, 3), bool)


# -- the explained function of a VO model ------------------------------------------------------

def _expand_state(state: State, batch: int) -> State:
    """A batch-1 state repeated to ``batch`` rows (a state of ``batch`` rows is kept)."""
    tensors = tuple(t if t.shape[0] == batch else t.expand(batch, *t.shape[1:]) for t in state_tensors(state))
    return rebuild_state(state, tensors)


def pair_forward(model, target, state: State = None, reference: torch.Tensor | None = None,
                 t_star: torch.Tensor | None = None) -> PairForward:
    """F(prev, cur) of a VO model (:class:`~avo_xai.models.protocol.VOModel`): both images through
    the model's ``preprocess``, one ``step`` from ``state`` (the state before the frame, batch 1,
    held fixed), ``to_xi`` against ``reference``, then ``target`` (a name or a callable
    ``(xi, T_star) -> (B,)``): the function the project's IG explains, for perturbed pairs."""
    target_fn = resolve_target(target, getattr(model, "target_cov", None))
    preprocess = getattr(model, "preprocess", default_preprocess)
    device = device_of(model)

    def forward(prev: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        prev, cur = prev.to(device), cur.to(device)
        pair = torch.cat([preprocess(prev), preprocess(cur)], dim=1)
        native, _ = model.step(pair, _expand_state(state, len(pair)))
        ref = None if reference is None else reference.to(device).expand(len(native), -1)
        xi = model.to_xi(native, ref) if hasattr(model, "to_xi") else native
        ts = None if t_star is None else t_star.to(device).expand(len(native), 4, 4)
        return target_fn(xi, ts)

    return forward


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


# -- ROAD's noisy linear imputation -------------------------------------------------------------

def _unanchored(removed: np.ndarray) -> np.ndarray:
    """Removed pixels whose 8-connected removed region touches no known pixel (nothing to
    impute them from)."""
    labels, n = ndimage.label(removed, structure=_EIGHT)
    if n == 0:
        return np.zeros_like(removed)
    border = removed & ndimage.binary_dilation(~removed, structure=_EIGHT)
    anchored = np.zeros(n + 1, bool)
    anchored[np.unique(labels[border])] = True
    anchored[0] = True
    return ~anchored[labels]


def _imputation_system(removed: np.ndarray, image: np.ndarray) -> tuple[sparse.csc_matrix, np.ndarray]:
    """The sparse system ``A u = r`` that sets every removed pixel u to the mean of its 8
    neighbours inside the image (unknown ones on the left, known ones on the right), per channel."""
    h, w = removed.shape
    ys, xs = np.nonzero(removed)
    n = len(ys)
    index = np.full((h, w), -1, np.int64)
    index[ys, xs] = np.arange(n)
    degree = np.zeros(n)
    rhs = np.zeros((n, image.shape[0]))
    rows, cols = [], []
    for dy, dx in _NEIGHBOURS:
        ny, nx = ys + dy, xs + dx
        inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        degree += inside
        src, ny, nx = np.nonzero(inside)[0], ny[inside], nx[inside]
        unknown = removed[ny, nx]
        rows.append(src[unknown])
        cols.append(index[ny[unknown], nx[unknown]])
        np.add.at(rhs, src[~unknown], image[:, ny[~unknown], nx[~unknown]].T.astype(np.float64))
    r, c = np.concatenate(rows), np.concatenate(cols)
    a = sparse.coo_matrix((-np.ones(len(r)), (r, c)), shape=(n, n)) + sparse.diags(degree)
    return a.tocsc(), rhs


def noisy_linear_imputation(image: np.ndarray, removed: np.ndarray, sigma: float = 0.01,
                            rng: np.random.Generator | None = None,
                            fallback: np.ndarray | None = None) -> np.ndarray:
    """ROAD's replacement of the ``removed`` pixels ((H, W) bool) of a (C, H, W) image in [0, 1].

    Each removed pixel becomes the mean of its 8 neighbours (those inside the image), the known
    ones fixed: one sparse linear system for all removed pixels, solved exactly, so an image that
    is linear in x and y is reproduced wherever all 8 neighbours exist. Gaussian noise of std
    ``sigma`` (seeded by ``rng``) is added to the imputed pixels only, and the result clipped to
    [0, 1]. A removed region that touches no known pixel has nothing to impute from: it takes
    ``fallback`` (C, H, W) there, or raises without one."""
    image = np.asarray(image)
    removed = np.asarray(removed, bool)
    if removed.shape != image.shape[1:]:
        raise AvoXaiError(f"the removal mask is {removed.shape} but the image is {image.shape[1:]}; pass an "
                          "(H, W) mask of the image's size")
    out = image.astype(np.float32, copy=True)
    lost = _unanchored(removed)
    if lost.any():
        if fallback is None:
            raise AvoXaiError("part of the removed area touches no known pixel, so there is nothing to impute "
                              "it from; pass fallback= (e.g. the baseline image) or remove less")
        out[:, lost] = np.asarray(fallback, np.float32)[:, lost]
    solve = removed & ~lost
    if not solve.any():
        return out
    a, rhs = _imputation_system(solve, image)
    values = splu(a).solve(rhs).T  # (C, n)
    if sigma > 0:
        values = values + sigma * (rng if rng is not None else np.random.default_rng(0)).standard_normal(values.shape)
    out[:, solve] = np.clip(values, 0.0, 1.0)
    return out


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


def _perturbed_pairs(x: np.ndarray, b: np.ndarray, grid: PatchGrid, ordering: np.ndarray, counts: np.ndarray,
                     kind: str, replacement: str, sigma: float, rng: np.random.Generator):
    """The pairs (P, 2, 3, H, W) along one curve, and which points are defined (P,)."""
    images = np.empty((len(counts), *x.shape), np.float32)
    defined = np.ones(len(counts), bool)
    for p, c in enumerate(counts):
        changed = grid.mask(ordering[:c])
        removed = changed if kind == "deletion" else ~changed
        if replacement == "plain":
            images[p] = np.where(removed[:, None], b, x)
        elif not (~removed).any():  # ROAD: nothing left to impute from
            defined[p] = False
            images[p] = b
        else:
            for i in range(2):
                images[p, i] = noisy_linear_imputation(x[i], removed[i], sigma, rng, fallback=b[i])
    return images, defined


def _curve_values(forward: PairForward, x: np.ndarray, b: np.ndarray, grid: PatchGrid, ordering: np.ndarray,
                  counts: np.ndarray, kind: str, replacement: str, sigma: float, rng: np.random.Generator,
                  batch: int) -> np.ndarray:
    images, defined = _perturbed_pairs(x, b, grid, ordering, counts, kind, replacement, sigma, rng)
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

    curves, spread = {}, {}
    for ki, kind in enumerate(kinds):
        for ri, replacement in enumerate(replacements):
            for oi, order in enumerate(orders):
                runs = np.stack([_curve_values(forward, x, b, grid, ordering, counts, kind, replacement, sigma,
                                               np.random.default_rng([seed, ki, ri, oi, j]), batch)
                                 for j, ordering in enumerate(orderings[order])])
                curves[(kind, order, replacement)] = runs.mean(0)
                if order == "random":
                    spread[(kind, order, replacement)] = runs.std(0)
    return FaithfulnessCurves(frame=frame, fractions=counts / grid.n, counts=counts, curves=curves,
                              f_input=float(f_input), f_baseline=float(f_baseline), n_patches=grid.n, patch=patch,
                              by=by, random_std=spread)


# -- captum's infidelity and sensitivity for the pair --------------------------------------------

def _batched(t: torch.Tensor, name: str) -> torch.Tensor:
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4:
        raise AvoXaiError(f"{name} must be (B, 3, H, W) or (3, H, W), not shape {tuple(t.shape)}")
    return t.float()


def _pair(values, name: str) -> tuple[torch.Tensor, torch.Tensor]:
    if not (isinstance(values, (tuple, list)) and len(values) == 2):
        raise AvoXaiError(f"{name} must be a pair (prev, cur) of tensors")
    return _batched(torch.as_tensor(values[0]), f"{name}[0]"), _batched(torch.as_tensor(values[1]), f"{name}[1]")


def _examples_per_batch(batch: int, bsz: int, n_perturb: int) -> int:
    """captum's ``max_examples_per_batch``: whole multiples of the input batch, at most all."""
    return bsz * min(max(batch // bsz, 1), n_perturb)


def infidelity(forward: PairForward, inputs, attributions, baselines=None, n_perturb: int = 32,
               sigma: float = 0.05, seed: int = 0, normalize: bool = False, batch: int = 16) -> torch.Tensor:
    """(B,) infidelity (Yeh et al. 2019) of an attribution of the pair via
    :func:`captum.metrics.infidelity`: E[(attr . I - (F(x) - F(x - I)))^2] over Gaussian noise I
    of std ``sigma`` in the [0, 1] input range (x - I clipped to it), seeded.

    ``inputs``, ``attributions``: (prev, cur), (B, 3, H, W) or (3, H, W) each. Without
    ``baselines`` the attribution is per unit of input (a gradient); with them it is relative to
    the baseline (IG, gradient x (x - b)), and I enters as I / (x - b), captum's convention for
    attributions multiplied by inputs. ``normalize`` rescales the attribution by the least-squares
    factor first (scale-free). 0 is perfectly faithful to first order."""
    x = _pair(inputs, "inputs")
    attr = _pair(attributions, "attributions")
    base = None if baselines is None else _pair(baselines, "baselines")
    if any(a.shape != i.shape for a, i in zip(attr, x)):
        raise AvoXaiError("attributions and inputs differ in shape; pass one map per image of the pair")
    gen = torch.Generator().manual_seed(seed)

    def perturb(inputs_, baselines_=None):
        noisy = tuple((t - sigma * torch.randn(t.shape, generator=gen)).clamp(0.0, 1.0) for t in inputs_)
        if baselines_ is None:
            steps = tuple(t - n for t, n in zip(inputs_, noisy))
        else:
            steps = tuple(torch.where(t != bb, (t - n) / torch.where(t != bb, t - bb, 1.0), t - n)
                          for t, n, bb in zip(inputs_, noisy, baselines_))
        return steps, noisy

    per = _examples_per_batch(batch, len(x[0]), n_perturb)
    with torch.no_grad():
        return captum_infidelity(forward, perturb, x, attr, baselines=base, n_perturb_samples=n_perturb,
                                 max_examples_per_batch=per, normalize=normalize)


def sensitivity(explain_fn: ExplainFn, inputs, radius: float = 0.02, n_perturb: int = 10, seed: int = 0,
                batch: int = 16) -> torch.Tensor:
    """(B,) max-sensitivity (Yeh et al. 2019) of an explanation via
    :func:`captum.metrics.sensitivity_max`: the largest relative change ||e(x') - e(x)|| / ||e(x)||
    (Frobenius norm over both maps) for x' uniform in the L-infinity ball of ``radius`` around x,
    in the [0, 1] input range (clipped to it), seeded. 0: the explanation is locally constant.

    ``explain_fn(prev, cur) -> (attr_prev, attr_cur)`` runs with gradients enabled (captum calls
    it under ``torch.no_grad``), so gradient methods work unchanged."""
    x = _pair(inputs, "inputs")
    gen = torch.Generator().manual_seed(seed)

    def perturb(inputs_, perturb_radius):
        return tuple((t + (2 * torch.rand(t.shape, generator=gen) - 1) * perturb_radius).clamp(0.0, 1.0)
                     for t in inputs_)

    def explain(inputs_):
        with torch.enable_grad():
            out = explain_fn(*inputs_)
        return tuple(t.detach() for t in out)

    per = _examples_per_batch(batch, len(x[0]), n_perturb)
    return sensitivity_max(explain, x, perturb_func=perturb, perturb_radius=radius, n_perturb_samples=n_perturb,
                           max_examples_per_batch=per)
