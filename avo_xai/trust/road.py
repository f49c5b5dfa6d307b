"""ROAD's noisy linear imputation (Rong et al., "A Consistent and Efficient Evaluation Strategy
for Attribution Methods", ICML 2022): removed pixels filled from their known neighbours, so that
the shape of a removed region does not tell the model that something was removed.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import sparse
from scipy.linalg import blas, lapack
from scipy.sparse.linalg import splu

from avo_xai.errors import AvoXaiError, NumericalError

_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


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
    impute them from): all of them where the whole image is removed, else none. A region short of
    the whole image has a pixel with a 4-neighbour outside it, and that neighbour is known (a
    removed one would be in the region), so only the whole image can go unanchored."""
    return removed.copy() if removed.all() else np.zeros_like(removed)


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
        # the vertical runs of removed cells, column by column, top down
        padded = np.zeros((removed_cells.shape[0] + 2, removed_cells.shape[1]), np.int8)
        padded[1:-1] = removed_cells
        edges = np.diff(padded, axis=0).T  # (columns, rows + 1)
        for (j, k1), (_, stop) in zip(np.argwhere(edges == 1).tolist(), np.argwhere(edges == -1).tolist()):
            k2 = stop - 1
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


_BLAS_LIMITED = [0]  # depth of the _one_blas_thread contexts entered


@contextmanager
def _one_blas_thread():
    """A context that keeps BLAS to one thread: the cell solver makes many small dense calls,
    which BLAS threads only slow down, by orders of magnitude when the cores are busy. Entered once
    for many solves (a frame's curves), since setting the limit costs a good part of a solve; a
    no-op inside another, and where threadpoolctl is not installed."""
    controller = _blas_controller()
    if controller is None or _BLAS_LIMITED[0]:
        yield
        return
    with controller.limit(limits=1, user_api="blas"):
        _BLAS_LIMITED[0] += 1
        try:
            yield
        finally:
            _BLAS_LIMITED[0] -= 1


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


class RoadFills:
    """The imputed values of the removed pixels of a pair's two images, keyed by mask: a mask met
    again (deletion at k patches of one order is insertion at n - k of the reversed order, and an
    image whose patches did not change between two points keeps its mask) is solved once, and
    forgotten after its last expected use. The noise is drawn afresh on every use. ``solved``
    yields (key, fill) of every distinct mask in the order of first use (``_imputation_pool``
    solves them, inline or in workers)."""

    def __init__(self, uses: Counter, solved) -> None:
        self.uses, self.solved = uses, solved
        self.kept: dict[tuple[int, bytes], tuple[np.ndarray, np.ndarray]] = {}

    @staticmethod
    def key(i: int, removed: np.ndarray) -> tuple[int, bytes]:
        return i, np.packbits(removed).tobytes()

    def __call__(self, i: int, removed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = self.key(i, removed)
        found = self.kept.get(key)
        if found is None:
            found = self._next(key)
        left = self.uses.get(key, 1) - 1
        self.uses[key] = left
        if left > 0:
            self.kept[key] = found
        else:
            self.kept.pop(key, None)
        return found

    def _next(self, key: tuple[int, bytes]) -> tuple[np.ndarray, np.ndarray]:
        for other, fill in self.solved:
            if other == key:
                return fill
            self.kept[other] = fill  # asked for later
        raise AvoXaiError("ROAD's fills ran out before the curves did; report this with the patch size")
