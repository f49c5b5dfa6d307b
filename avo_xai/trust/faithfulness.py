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

from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pandas as pd
import torch
from captum.metrics import infidelity as captum_infidelity
from captum.metrics import sensitivity_max
from scipy import ndimage, sparse
from scipy.integrate import trapezoid
from scipy.linalg import blas, lapack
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
#
# Every removed pixel u_i is the mean of its 8 neighbours inside the image: n_i u_i - (removed
# neighbours) = (known neighbours), n_i the neighbour count. That matrix is symmetric positive
# definite wherever each removed region touches a known pixel. ROAD removes whole patches, so
# the solve below uses the patch layout: a removed cell (a patch less its last row and column) is
# eliminated exactly with constants that depend only on its shape, a removed vertical run of cells
# in one patch column likewise, which leaves one dense system per separator column (the patches'
# last columns), chained left to right and solved by block Cholesky. Any other mask takes a
# sparse LU of the full system.

_FAST_CELLS = (16, 8)  # cell sizes tried for a mask that does not say which patches it removes
_MAX_CELL = 32  # larger cells would make the per-shape constants costly to set up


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


def _neighbour_sum(a: np.ndarray) -> np.ndarray:
    """Sum of the (up to) 8 neighbours inside the image of every pixel of a (..., H, W) array."""
    h, w = a.shape[-2:]
    padded = np.zeros((*a.shape[:-2], h + 2, w + 2), a.dtype)
    padded[..., 1:-1, 1:-1] = a
    out = np.zeros_like(a)
    for dy, dx in _NEIGHBOURS:
        out += padded[..., 1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
    return out


def _imputation_system(removed: np.ndarray, image: np.ndarray) -> tuple[sparse.csc_matrix, np.ndarray]:
    """The sparse system ``A u = r`` that sets every removed pixel u to the mean of its 8
    neighbours inside the image (unknown ones on the left, known ones on the right), per channel;
    unknowns in raster order, ``r`` of shape (n, C)."""
    h, w = removed.shape
    n = int(np.count_nonzero(removed))
    index = np.full((h + 2, w + 2), -1, np.int64)
    index[1:-1, 1:-1][removed] = np.arange(n)
    rows, cols = [np.arange(n)], [np.arange(n)]
    values = [_neighbour_sum(np.ones((h, w)))[removed]]
    for dy, dx in _NEIGHBOURS:
        other = index[1 + dy:1 + dy + h, 1 + dx:1 + dx + w][removed]
        hit = other >= 0
        rows.append(np.flatnonzero(hit))
        cols.append(other[hit])
        values.append(-np.ones(int(hit.sum())))
    a = sparse.csc_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    known = np.asarray(image, np.float64) * ~removed
    return a, np.ascontiguousarray(_neighbour_sum(known)[:, removed].T)


def _sparse_fill(image: np.ndarray, solve: np.ndarray) -> np.ndarray:
    """(C, n) imputed values of the ``solve`` pixels (raster order) by a sparse LU of the system."""
    a, rhs = _imputation_system(solve, image)
    return splu(a, permc_spec="MMD_AT_PLUS_A").solve(rhs).T


def _bands(size: int, cell: int) -> list[tuple[int, int]]:
    """[start, stop) of the cells along one axis: each cell's last row (column) is a separator,
    except where the image ends."""
    return [(s, s + cell - 1 if s + cell - 1 <= size - 2 else size) for s in range(0, size, cell)]


def _touching(a: np.ndarray, b: np.ndarray, width: int) -> np.ndarray:
    """(len(a), len(b)) True where flat pixels a and b are equal or 8-neighbours."""
    (ay, ax), (by, bx) = np.divmod(a, width), np.divmod(b, width)
    return (np.abs(ay[:, None] - by[None]) <= 1) & (np.abs(ax[:, None] - bx[None]) <= 1)


@dataclass(frozen=True)
class _Run:
    """A removed vertical run of cells in one patch column, with its separator rows, eliminated
    onto its ring: the separator columns left and right (rows ``ylo:yhi``) and the known rows
    above and below. Flat pixel indices are for the strip whose first column is ``x0``."""

    x0: int
    seg: np.ndarray  # the separator rows inside the run
    ring: np.ndarray  # left column, right column, row above, row below
    n_left: int
    n_right: int
    ylo: int
    yhi: int
    to_lines: np.ndarray  # (ring, left + right): what the run adds to the separator columns' equations, negated
    seg_from_ring: np.ndarray  # (ring, seg): the run's separator values from its ring values


class _CellSolver:
    """Exact ROAD imputation on an (H, W) image, W >= H, whose removed set is a union of the
    patches of a ``cell``-px grid anchored at the top left (ROAD's patches), give or take pixels
    of the separator columns (the patches' last columns). A patch is a cell and its separators,
    its last row and column. The constants depend only on the geometry, so one solver serves
    every mask of that size."""

    def __init__(self, height: int, width: int, cell: int) -> None:
        self.height, self.width = height, width
        h, w = height, width
        flat = np.arange(h * w).reshape(h, w)
        self.degree = _neighbour_sum(np.ones((h, w)))
        self.row_bands, self.col_bands = _bands(h, cell), _bands(w, cell)
        nr, nc = len(self.row_bands), len(self.col_bands)
        cell_of = np.full((h, w), -1, np.int64)
        shapes: dict[tuple, list[int]] = {}
        for k, (r0, r1) in enumerate(self.row_bands):
            for j, (c0, c1) in enumerate(self.col_bands):
                cell_of[r0:r1, c0:c1] = k * nc + j
                shapes.setdefault((r1 - r0, c1 - c0, r0 > 0, r1 < h, c0 > 0, c1 < w), []).append(k * nc + j)
        self.cell_of = cell_of.ravel()
        self.in_cell = self.cell_of >= 0
        self.cell_size = np.bincount(self.cell_of[self.in_cell], minlength=nr * nc)
        self.cell_types = []  # (cell ids, ring (k, g), interior (k, m), interior_from_ring (g, m))
        self.cell_ring: list = [None] * (nr * nc)  # per cell: (ring, schur)
        for cids in shapes.values():
            cids = np.asarray(cids)
            (r0, r1), (c0, c1) = self.row_bands[cids[0] // nc], self.col_bands[cids[0] % nc]
            y0, y1, x0, x1 = max(r0 - 1, 0), min(r1 + 1, h), max(c0 - 1, 0), min(c1 + 1, w)
            inside = np.zeros((y1 - y0, x1 - x0), bool)
            inside[r0 - y0:r1 - y0, c0 - x0:c1 - x0] = True
            interior, ring = flat[y0:y1, x0:x1][inside], flat[y0:y1, x0:x1][~inside]
            neighbours = _touching(interior, interior, w) & ~np.eye(len(interior), dtype=bool)
            lap = np.diag(self.degree.ravel()[interior]) - neighbours
            couple = _touching(interior, ring, w).astype(np.float64)
            harmonic = np.linalg.solve(lap, couple)  # interior values from ring values
            schur = couple.T @ harmonic
            schur = (schur + schur.T) / 2
            shift = np.array([self.row_bands[c // nc][0] * w + self.col_bands[c % nc][0] for c in cids]) - (r0 * w + c0)
            rings = ring[None] + shift[:, None]
            self.cell_types.append((cids, rings, interior[None] + shift[:, None], np.ascontiguousarray(harmonic.T)))
            for c, r in zip(cids, rings):
                self.cell_ring[c] = (r, schur)
        # the separator rows outside the separator columns: each belongs to the cell above it
        seg = [(r1 * w + np.arange(c0, c1), k * nc + j) for k, (_, r1) in enumerate(self.row_bands) if r1 < h
               for j, (c0, c1) in enumerate(self.col_bands)]
        self.seg_pixels = np.concatenate([p for p, _ in seg]) if seg else np.zeros(0, np.int64)
        self.seg_owner = np.concatenate([np.full(len(p), c) for p, c in seg]) if seg else np.zeros(0, np.int64)
        self.line_x = np.array([c1 for _, c1 in self.col_bands if c1 < w], np.int64)
        line_degree = self.degree[:, self.line_x[0]] if len(self.line_x) else np.zeros(h)
        self.line_matrix = np.diag(line_degree) - np.eye(h, k=1) - np.eye(h, k=-1)
        self.line_pixels = self.line_x[None, :] + w * np.arange(h)[:, None]  # (H, lines)
        self._runs: dict[tuple, _Run] = {}

    def run(self, j: int, k1: int, k2: int) -> _Run:
        """The run of cells k1..k2 of patch column j (computed once per shape)."""
        c0, c1 = self.col_bands[j]
        key = (c1 - c0, j > 0, c1 < self.width, k1, k2)
        if key not in self._runs:
            self._runs[key] = self._make_run(j, k1, k2)
        return self._runs[key]

    def _make_run(self, j: int, k1: int, k2: int) -> _Run:
        h, w, nc = self.height, self.width, len(self.col_bands)
        c0, c1 = self.col_bands[j]
        top = self.row_bands[k1][0]
        stop = self.row_bands[k2][1] + 1 if self.row_bands[k2][1] < h else h  # removed rows [top, stop)
        cols = np.arange(c0, c1)
        seg_rows = np.array([self.row_bands[k][1] for k in range(k1, k2 + 1) if self.row_bands[k][1] < h], np.int64)
        seg = (seg_rows[:, None] * w + cols[None]).ravel()
        ylo, yhi = max(top - 1, 0), min(stop + 1, h)
        none = np.zeros(0, np.int64)
        left = np.arange(ylo, yhi) * w + c0 - 1 if j > 0 else none
        right = np.arange(ylo, yhi) * w + c1 if c1 < w else none
        above = (top - 1) * w + cols if top > 0 else none
        below = stop * w + cols if stop < h else none
        ring = np.concatenate([left, right, above, below])
        phi = np.concatenate([seg, ring])
        ns = len(seg)
        where = np.full(h * w, -1, np.int64)
        where[phi] = np.arange(len(phi))
        cells = np.zeros((len(phi), len(phi)))  # the run's cells, eliminated
        for k in range(k1, k2 + 1):
            r, schur = self.cell_ring[k * nc + j]
            cells[np.ix_(where[r], where[r])] += schur
        adj = (_touching(phi, phi, w) & ~np.eye(len(phi), dtype=bool)).astype(np.float64)
        seg_matrix = np.diag(self.degree.ravel()[seg]) - adj[:ns, :ns] - cells[:ns, :ns]
        couple = adj[:ns, ns:] + cells[:ns, ns:]
        seg_from_ring = np.linalg.solve(seg_matrix, couple) if ns else np.zeros((0, len(ring)))
        schur = cells[ns:, ns:] + couple.T @ seg_from_ring
        lines = len(left) + len(right)
        return _Run(x0=c0, seg=seg, ring=ring, n_left=len(left), n_right=len(right), ylo=ylo, yhi=yhi,
                    to_lines=np.ascontiguousarray(((schur + schur.T) / 2)[:, :lines]),
                    seg_from_ring=np.ascontiguousarray(seg_from_ring.T))

    def fill(self, image: np.ndarray, solve: np.ndarray) -> np.ndarray | None:
        """(C, n) imputed values of the ``solve`` pixels (raster order), or None when ``solve``
        is not a union of cells, each with its separator row, plus any separator-column pixels
        (then this solver does not apply)."""
        c, h, w = image.shape
        solve_flat = solve.ravel()
        count = np.bincount(self.cell_of[solve_flat & self.in_cell], minlength=self.cell_size.size)
        if not np.all((count == 0) | (count == self.cell_size)):
            return None
        flat_removed = count == self.cell_size
        if not np.array_equal(solve_flat[self.seg_pixels], flat_removed[self.seg_owner]):
            return None
        removed_cells = flat_removed.reshape(len(self.row_bands), len(self.col_bands))
        x = image.reshape(c, h * w).astype(np.float64)
        known_x = x * ~solve_flat
        n_lines = len(self.line_x)
        # the known neighbours' sum at the separator columns, the only right-hand side left
        around = known_x.reshape(c, h, w)[:, :, self.line_x[:, None] + np.arange(-1, 2)].sum(-1)  # (C, H, lines)
        line_rhs = around.copy()
        line_rhs[:, 1:] += around[:, :-1]
        line_rhs[:, :-1] += around[:, 1:]
        line_rhs = np.ascontiguousarray((line_rhs - known_x[:, self.line_pixels]).transpose(0, 2, 1))  # (C, lines, H)
        diag = np.broadcast_to(self.line_matrix, (n_lines, h, h)).copy()
        off = np.zeros((max(n_lines - 1, 0), h, h))
        runs = []
        for j in np.flatnonzero(removed_cells.any(0)):
            edges = np.diff(np.concatenate([[0], removed_cells[:, j].view(np.int8), [0]]))
            for k1, k2 in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1):
                run = self.run(j, k1, k2)
                shift = self.col_bands[j][0] - run.x0
                runs.append((run, shift))
                a, b, nl, nr = run.ylo, run.yhi, run.n_left, run.n_right
                if not nl + nr:
                    continue
                s = run.to_lines
                to_lines = known_x[:, run.ring + shift] @ s  # known ring values -> line rows
                if nl:
                    diag[j - 1, a:b, a:b] -= s[:nl, :nl]
                    line_rhs[:, j - 1, a:b] += to_lines[:, :nl]
                if nr:
                    diag[j, a:b, a:b] -= s[nl:nl + nr, nl:nl + nr]
                    line_rhs[:, j, a:b] += to_lines[:, nl:]
                if nl and nr:
                    off[j - 1, a:b, a:b] -= s[:nl, nl:nl + nr]
        vals = x.copy()
        self._solve_lines(solve_flat, diag, off, line_rhs, vals)
        for run, shift in runs:
            if len(run.seg):
                vals[:, run.seg + shift] = vals[:, run.ring + shift] @ run.seg_from_ring
        for cids, rings, interiors, from_ring in self.cell_types:
            pick = flat_removed[cids]
            if pick.any():
                r, i = rings[pick], interiors[pick]
                vals[:, i] = (vals[:, r].reshape(-1, r.shape[1]) @ from_ring).reshape(c, *i.shape)
        return vals[:, solve_flat]

    def _solve_lines(self, solve_flat, diag, off, line_rhs, vals) -> None:
        """Block Cholesky of the block-tridiagonal system of the separator columns (removed rows
        only); writes their values into ``vals``."""
        c = vals.shape[0]
        removed = solve_flat[self.line_pixels]  # (H, lines)
        rows = [np.flatnonzero(removed[:, j]) for j in range(len(self.line_x))]
        factors, carried, carried_rhs = [], None, None
        for j, r in enumerate(rows):
            nxt = rows[j + 1] if j + 1 < len(rows) else np.zeros(0, np.int64)
            m, k = len(r), len(nxt)
            block = np.empty((m, m + k + c))
            block[:, :m] = diag[j].take(r, 0).take(r, 1)
            if k:
                block[:, m:m + k] = off[j].take(r, 0).take(nxt, 1)
            block[:, m + k:] = line_rhs[:, j, r].T
            if carried is not None and len(carried):
                block[:, :m] -= carried.T @ carried
                block[:, m + k:] -= carried.T @ carried_rhs
            if not m:
                factors.append(None)
                carried, carried_rhs = None, None
                continue
            chol, info = lapack.dpotrf(block[:, :m], lower=1, clean=1)
            if info != 0:
                raise NumericalError("the ROAD imputation system is not positive definite; report this with the "
                                     "image size and patch size")
            solved = blas.dtrsm(1.0, chol, block[:, m:], lower=1)
            carried, carried_rhs = solved[:, :k], solved[:, k:]
            factors.append((chol, carried, carried_rhs))
        after = np.zeros((0, c))
        for j in range(len(rows) - 1, -1, -1):
            if factors[j] is None:
                after = np.zeros((0, c))
                continue
            chol, coupling, y = factors[j]
            after = blas.dtrsm(1.0, chol, y - coupling @ after, lower=1, trans_a=1)
            vals[:, self.line_x[j] + self.width * rows[j]] = after.T


@lru_cache(maxsize=1)
def _blas_controller():
    """threadpoolctl's controller of the loaded BLAS libraries, or None without threadpoolctl."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:
        return None
    return ThreadpoolController()


def _one_blas_thread():
    """A context that keeps BLAS to one thread: the cell solver makes many small dense calls,
    which BLAS threads only slow down, by orders of magnitude when the cores are busy. A no-op
    where threadpoolctl is not installed."""
    controller = _blas_controller()
    return nullcontext() if controller is None else controller.limit(limits=1, user_api="blas")


@lru_cache(maxsize=4)
def _cell_solver(height: int, width: int, cell: int) -> _CellSolver:
    return _CellSolver(height, width, cell)


def _solver_cell(patch: int) -> int | None:
    """The cell size of the fast solve for masks of ``patch``-px patches: the patch itself, or its
    largest divisor that keeps the set-up cheap; None below 4 px."""
    for cell in range(min(patch, _MAX_CELL), 3, -1):
        if patch % cell == 0:
            return cell
    return None


def _harmonic_fill(image: np.ndarray, solve: np.ndarray, patch: int | None = None) -> np.ndarray:
    """(C, n) values of the ``solve`` pixels (raster order) that solve ROAD's system exactly:
    the cell solver when ``solve`` is a union of ``patch``-px patches (any of ``_FAST_CELLS``
    tried when None), else a sparse LU."""
    _, h, w = image.shape
    transposed = h > w  # the separator columns run along the shorter side
    img, mask = (image.transpose(0, 2, 1), solve.T) if transposed else (image, solve)
    cells = _FAST_CELLS if patch is None else (_solver_cell(patch),)
    for cell in cells:
        if cell is None or cell >= max(h, w):
            continue
        with _one_blas_thread():
            values = _cell_solver(*mask.shape, cell).fill(img, mask)
        if values is not None:
            if transposed:  # back from the transposed raster order
                ty, tx = np.divmod(np.flatnonzero(mask), h)
                values = values[:, np.argsort(tx * w + ty)]
            return values
    return _sparse_fill(image, solve)


def _impute(image: np.ndarray, removed: np.ndarray, sigma: float, rng: np.random.Generator | None,
            fallback: np.ndarray | None, fill: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """noisy_linear_imputation with the anchoring and the solve given by ``fill(removed) ->
    (unanchored mask, (C, n) values of removed & ~unanchored)``."""
    out = image.astype(np.float32, copy=True)
    lost, values = fill(removed)
    if lost.any():
        if fallback is None:
            raise AvoXaiError("part of the removed area touches no known pixel, so there is nothing to impute "
                              "it from; pass fallback= (e.g. the baseline image) or remove less")
        out[:, lost] = np.asarray(fallback, np.float32)[:, lost]
    if values.shape[1] == 0:
        return out
    if sigma > 0:
        values = values + sigma * (rng if rng is not None else np.random.default_rng(0)).standard_normal(values.shape)
    out[:, removed & ~lost] = np.clip(values, 0.0, 1.0)
    return out


def _anchored_fill(image: np.ndarray, removed: np.ndarray, patch: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(unanchored pixels, (C, n) imputed values of the other removed pixels)."""
    lost = _unanchored(removed)
    solve = removed & ~lost
    if not solve.any():
        return lost, np.zeros((image.shape[0], 0))
    return lost, _harmonic_fill(image, solve, patch)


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
    return _impute(image, removed, sigma, rng, fallback, lambda r: _anchored_fill(image, r, None))


class _RoadFills:
    """The imputed values of the removed pixels of a pair's two images, keyed by mask: a mask met
    again (deletion at k patches of one order is insertion at n - k of the reversed order, and an
    image whose patches did not change between two points keeps its mask) is solved once, and
    forgotten after its last expected use. The noise is drawn afresh on every use."""

    def __init__(self, x: np.ndarray, patch: int, uses: Counter) -> None:
        self.x, self.patch, self.uses = x, patch, uses
        self.kept: dict[tuple[int, bytes], tuple[np.ndarray, np.ndarray]] = {}

    @staticmethod
    def key(i: int, removed: np.ndarray) -> tuple[int, bytes]:
        return i, np.packbits(removed).tobytes()

    def __call__(self, i: int, removed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = self.key(i, removed)
        found = self.kept.get(key)
        if found is None:
            found = _anchored_fill(self.x[i], removed, self.patch)
        left = self.uses.get(key, 1) - 1
        self.uses[key] = left
        if left > 0:
            self.kept[key] = found
        else:
            self.kept.pop(key, None)
        return found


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
                     fills: _RoadFills | None = None):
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
                  batch: int, fills: _RoadFills | None = None) -> np.ndarray:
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
        uses = Counter(_RoadFills.key(i, removed[i]) for kind in kinds for order in orders
                       for ordering in orderings[order] for c in counts
                       for removed in [_removed(grid, ordering, c, kind)] if (~removed).any() for i in range(2))
        fills = _RoadFills(x, patch, uses)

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
