"""ROAD's fast imputation solve: the same values as a direct sparse solve of the system, and the
same faithfulness curves as imputing every point on its own."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import ndimage, sparse
from scipy.sparse.linalg import spsolve

from avo_xai.trust.curves import PatchGrid, faithfulness_of_frame, patch_order
from avo_xai.trust.road import _cell_solver, _harmonic_fill, _unanchored, noisy_linear_imputation

H, W = 96, 312  # the shipped models' input size


def _image(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """Smooth structure plus pixel noise, in [0, 1]."""
    rng = np.random.default_rng(seed)
    smooth = ndimage.gaussian_filter(rng.uniform(0, 1, (3, h, w)), (0, 4, 4))
    smooth = (smooth - smooth.min()) / np.ptp(smooth)
    return np.clip(0.8 * smooth + 0.2 * rng.uniform(0, 1, (3, h, w)), 0, 1).astype(np.float32)


def _direct(image: np.ndarray, solve: np.ndarray) -> np.ndarray:
    """(C, n) solution by spsolve of the system written out here: n_i u_i minus the removed
    neighbours equals the sum of the known neighbours, n_i the neighbours inside the image."""
    h, w = solve.shape
    ys, xs = np.nonzero(solve)
    index = -np.ones((h, w), np.int64)
    index[ys, xs] = np.arange(len(ys))
    rows, cols = [], []
    rhs = np.zeros((len(ys), image.shape[0]))
    degree = np.zeros(len(ys))
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == dx == 0:
                continue
            ny, nx = ys + dy, xs + dx
            ok = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
            degree += ok
            src, ny, nx = np.flatnonzero(ok), ny[ok], nx[ok]
            unknown = solve[ny, nx]
            rows.append(src[unknown])
            cols.append(index[ny[unknown], nx[unknown]])
            np.add.at(rhs, src[~unknown], image[:, ny[~unknown], nx[~unknown]].T.astype(np.float64))
    r, c = np.concatenate(rows), np.concatenate(cols)
    a = sparse.csc_matrix((np.concatenate([-np.ones(len(r)), degree]),
                           (np.concatenate([r, np.arange(len(ys))]), np.concatenate([c, np.arange(len(ys))]))),
                          shape=(len(ys), len(ys)))
    return np.asarray(spsolve(a, rhs)).T


def _patches(h: int, w: int, patch: int, chosen) -> np.ndarray:
    return PatchGrid(h, w, patch).mask(np.asarray(chosen))[0]  # the first image's (H, W) mask


def _check_fast(image: np.ndarray, removed: np.ndarray, patch: int) -> float:
    solve = removed & ~_unanchored(removed)
    assert solve.any()
    _, h, w = image.shape
    tall = h > w
    solver = _cell_solver(*(solve.T.shape if tall else solve.shape), patch)
    # the cell solver applies to this mask (a sparse LU fallback would pass trivially)
    assert solver.fill(image.transpose(0, 2, 1) if tall else image, solve.T if tall else solve) is not None
    return float(np.abs(_harmonic_fill(image, solve, patch) - _direct(image, solve)).max())


def test_fast_solve_matches_spsolve_on_random_patch_masks():
    image = _image(0)
    grid = PatchGrid(H, W, 16)
    rng = np.random.default_rng(1)
    for share in (0.3, 0.9):  # ROAD's range: a few patches to nearly all of them
        chosen = rng.permutation(grid.per_image)[:int(share * grid.per_image)]
        assert _check_fast(image, _patches(H, W, 16, chosen), 16) < 1e-4


def test_fast_solve_matches_spsolve_on_one_large_removed_region():
    image = _image(2)
    rows, cols = np.meshgrid(np.arange(1, 6), np.arange(1, 19), indexing="ij")  # all but the outer patches
    removed = _patches(H, W, 16, (rows * 20 + cols).ravel())
    assert removed.mean() > 0.7
    assert _check_fast(image, removed, 16) < 1e-4
    # a region that cuts through patches goes to the sparse LU, with the same answer
    yy, xx = np.mgrid[0:H, 0:W]
    disk = (yy - 50) ** 2 + ((xx - 150) / 2.5) ** 2 < 40 ** 2
    out = noisy_linear_imputation(image, disk, sigma=0.0)
    assert np.abs(out[:, disk] - np.clip(_direct(image, disk), 0, 1)).max() < 1e-4


def test_masks_off_the_patch_grid_are_solved_right():
    """Separator columns may be removed or kept on their own; any other departure from whole
    patches (here a kept separator row under removed cells) goes to the sparse LU."""
    image = _image(11)
    chosen = np.random.default_rng(12).permutation(120)[:50]
    removed = _patches(H, W, 16, chosen)
    removed[:, 16 * 7 - 1] = True  # a whole separator column
    removed[40:70, 16 * 12 - 1] = False  # part of another
    assert _check_fast(image, removed, 16) < 1e-4
    block = _patches(H, W, 16, [21, 22, 41, 42])
    block[31, 16:48] = False  # the separator row between the two rows of patches
    solve = block & ~_unanchored(block)
    assert _cell_solver(H, W, 16).fill(image, solve) is None
    assert np.abs(_harmonic_fill(image, solve, 16) - _direct(image, solve)).max() < 1e-4


@pytest.mark.parametrize("h, w, patch", [(37, 53, 8), (70, 22, 8), (40, 40, 5)])
def test_fast_solve_on_other_sizes_tall_images_and_edge_patches(h, w, patch):
    image = _image(3, h, w)
    grid = PatchGrid(h, w, patch)
    chosen = np.random.default_rng(4).permutation(grid.per_image)[:int(0.6 * grid.per_image)]
    assert _check_fast(image, _patches(h, w, patch, chosen), patch) < 1e-4


def test_road_curves_equal_imputing_every_point_on_its_own():
    """faithfulness_of_frame shares solves between points with the same mask; its ROAD curves
    are those of calling noisy_linear_imputation at every point with the curve's own seeds."""
    h, w, patch = 24, 40, 8
    x, b = np.stack([_image(5, h, w), _image(6, h, w)]), np.stack([_image(7, h, w), _image(8, h, w)]) * 0.3
    attr = np.random.default_rng(9).normal(size=(2, 3, h, w)).astype(np.float32)
    weight = np.random.default_rng(10).normal(size=(2, 3, h, w)).astype(np.float32)

    def value(prev, cur):  # a nonlinear F of both images
        return np.tanh((prev * weight[0]).sum() / 50) + ((cur * weight[1]).sum() / 50) ** 2

    def forward(prev, cur):
        return torch.tensor([value(p.numpy(), c.numpy()) for p, c in zip(prev, cur)])

    curves = faithfulness_of_frame(forward, x[0], x[1], b[0], b[1], attr[0], attr[1], patch=patch, steps=6,
                                   replacements=("road",), orders=("morf", "lerf"), seed=3)
    grid = PatchGrid(h, w, patch)
    counts = curves.counts
    for ki, kind in enumerate(("deletion", "insertion")):
        for oi, order in enumerate(("morf", "lerf")):
            rng = np.random.default_rng([3, ki, 0, oi, 0])
            ordering = patch_order(grid.relevance(attr), order)
            expected = []
            for c in counts:
                changed = grid.mask(ordering[:c])
                removed = changed if kind == "deletion" else ~changed
                if not (~removed).any():
                    expected.append(np.nan)
                    continue
                pair = [noisy_linear_imputation(x[i], removed[i], 0.01, rng, fallback=b[i]) for i in range(2)]
                expected.append(value(*pair))
            got = curves.curve(kind, order, "road")
            assert np.array_equal(np.isnan(got), np.isnan(expected))
            assert np.allclose(got, expected, atol=1e-5, equal_nan=True)


def test_road_fills_solved_by_worker_processes_give_the_same_curves(tmp_path, monkeypatch):
    """With workers the masks of a frame are solved in forked processes (seen by the pids that
    solved them), and every curve equals the inline one bit for bit."""
    import os

    from avo_xai.trust import _imputation_pool as pool
    from avo_xai.trust.curves import faithfulness_of_maps

    log = tmp_path / "pids"
    inner = pool._anchored_fill

    def logged(image, removed, patch):
        with open(log, "a") as fh:
            fh.write(f"{os.getpid()}\n")
        return inner(image, removed, patch)

    monkeypatch.setattr(pool, "_anchored_fill", logged)
    h, w, patch = 64, 160, 16
    x, b = np.stack([_image(1, h, w), _image(2, h, w)]), np.zeros((2, 3, h, w), np.float32)
    rng = np.random.default_rng(4)
    maps = {m: (rng.normal(size=(3, h, w)), rng.normal(size=(3, h, w)), "signed") for m in ("a", "b")}
    weight = torch.from_numpy(rng.normal(size=(2, 3, h, w)).astype(np.float32))

    def forward(prev, cur):
        return torch.tanh((prev * weight[0]).flatten(1).sum(1) / 40) + ((cur * weight[1]).flatten(1).sum(1) / 40) ** 2

    def curves(workers):
        log.unlink(missing_ok=True)
        found = faithfulness_of_maps(forward, x[0], x[1], b[0], b[1], maps, patch=patch, steps=10, n_random=2,
                                     replacements=("road",), seed=5, workers=workers)
        return found, set(log.read_text().split())

    inline, inline_pids = curves(1)
    pooled, pooled_pids = curves(2)
    assert inline_pids == {str(os.getpid())}
    assert pooled_pids and str(os.getpid()) not in pooled_pids  # the workers solved every mask
    for name in maps:
        assert inline[name].curves.keys() == pooled[name].curves.keys()
        for key, curve in inline[name].curves.items():
            assert np.array_equal(curve, pooled[name].curves[key], equal_nan=True), (name, key)
