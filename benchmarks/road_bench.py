"""ROAD's noisy linear imputation on the masks of one frame: the former solve against the current
one, side by side on the same masks, call by call.

    python benchmarks/road_bench.py [--size 96x312] [--patch 16] [--steps 20] [--n-random 5] [--json PATH]

The masks are those faithfulness_of_frame imputes for one frame at the shipped trust settings:
deletion and insertion, morf, lerf and --n-random random orders over the patches of both images,
ranked by a seeded random attribution, --steps points between the ends. The pair is two real
KITTI 06 frames (tests/data/kitti_mini) at the model input size, the baseline their blur.

- old: the imputation as it was before the cell solver: the system assembled with a Python loop
  over the 8 neighbours and factorised by scipy's splu for every image at every point
  (reimplemented below);
- new: what faithfulness_of_frame does now: each distinct mask solved once, by the cell solver;
- new, per call: the public noisy_linear_imputation on every mask (cell solver, no sharing).

All three draw the same seeded noise, so their images must agree: the run prints the seconds of
each, the speed-ups and the largest difference of the imputed images (targets: new at least 5x
faster than old, difference at most 1e-4), and writes the figures as JSON. The calls alternate,
so a drift of the machine's speed hits all three alike.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse.linalg import splu

from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.results import machine_info
from avo_xai.trust.curves import PatchGrid, _removed, patch_order
from avo_xai.trust.road import RoadFills as _RoadFills
from avo_xai.trust.road import _blas_controller, _impute, _unanchored, noisy_linear_imputation

REPO = Path(__file__).resolve().parents[1]
KITTI_MINI = REPO / "tests" / "data" / "kitti_mini"
TARGET = 5.0
TOLERANCE = 1e-4


def old_imputation(image: np.ndarray, removed: np.ndarray, sigma: float, rng: np.random.Generator,
                   fallback: np.ndarray) -> np.ndarray:
    """The former noisy_linear_imputation: loop-built system, one splu per call."""
    out = image.astype(np.float32, copy=True)
    lost = _unanchored(removed)
    out[:, lost] = fallback[:, lost]
    solve = removed & ~lost
    if not solve.any():
        return out
    h, w = solve.shape
    ys, xs = np.nonzero(solve)
    n = len(ys)
    index = np.full((h, w), -1, np.int64)
    index[ys, xs] = np.arange(n)
    degree, rhs, rows, cols = np.zeros(n), np.zeros((n, image.shape[0])), [], []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == dx == 0:
                continue
            ny, nx = ys + dy, xs + dx
            inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
            degree += inside
            src, ny, nx = np.nonzero(inside)[0], ny[inside], nx[inside]
            unknown = solve[ny, nx]
            rows.append(src[unknown])
            cols.append(index[ny[unknown], nx[unknown]])
            np.add.at(rhs, src[~unknown], image[:, ny[~unknown], nx[~unknown]].T.astype(np.float64))
    r, c = np.concatenate(rows), np.concatenate(cols)
    a = sparse.coo_matrix((-np.ones(len(r)), (r, c)), shape=(n, n)) + sparse.diags(degree)
    values = splu(a.tocsc()).solve(rhs).T
    values = values + sigma * rng.standard_normal(values.shape)
    out[:, solve] = np.clip(values, 0.0, 1.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="96x312", help="HxW, the shipped models' input")
    ap.add_argument("--patch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--n-random", type=int, default=5)
    ap.add_argument("--sigma", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default="benchmarks/results/road_bench.json")
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.split("x"))

    stack = FrameStack.load(KittiOdometry(KITTI_MINI).sequence("06"), range(0, 2), (h, w), progress=False)
    x = stack.images(0, 2).numpy().astype(np.float32)
    b = ndimage.gaussian_filter(x, (0, 0, 4, 4)).astype(np.float32)
    grid = PatchGrid(h, w, args.patch)
    relevance = grid.relevance(np.random.default_rng(args.seed).normal(size=x.shape))
    counts = np.unique(np.rint(np.linspace(0, grid.n, args.steps + 2)).astype(np.int64))
    perm_rng = np.random.default_rng(args.seed)
    orderings = [patch_order(relevance, "morf"), patch_order(relevance, "lerf")]
    orderings += [patch_order(relevance, "random", perm_rng) for _ in range(args.n_random)]
    curves = [(kind, ordering) for kind in ("deletion", "insertion") for ordering in orderings]
    uses = Counter(_RoadFills.key(i, removed[i]) for kind, ordering in curves for c in counts
                   for removed in [_removed(grid, ordering, c, kind)] if (~removed).any() for i in range(2))
    fills = _RoadFills(x, args.patch, uses)
    noisy_linear_imputation(x[0], _removed(grid, orderings[0], counts[1], "deletion")[0])  # set-up, not timed

    seconds = {"old": 0.0, "new": 0.0, "new_per_call": 0.0}
    worst, calls = 0.0, 0
    for ci, (kind, ordering) in enumerate(curves):
        rngs = {name: np.random.default_rng([args.seed, ci]) for name in seconds}
        for c in counts:
            removed = _removed(grid, ordering, c, kind)
            if not (~removed).any():
                continue
            for i in range(2):
                t = time.perf_counter()
                old = old_imputation(x[i], removed[i], args.sigma, rngs["old"], b[i])
                seconds["old"] += time.perf_counter() - t
                t = time.perf_counter()
                new = _impute(x[i], removed[i], args.sigma, rngs["new"], b[i], lambda r, i=i: fills(i, r))
                seconds["new"] += time.perf_counter() - t
                t = time.perf_counter()
                per_call = noisy_linear_imputation(x[i], removed[i], args.sigma, rngs["new_per_call"], b[i])
                seconds["new_per_call"] += time.perf_counter() - t
                worst = max(worst, float(np.abs(new - old).max()), float(np.abs(per_call - old).max()))
                calls += 1
    speedup = seconds["old"] / seconds["new"]
    rows = {"input": f"{h}x{w}", "patch": args.patch, "steps": args.steps, "n_random": args.n_random,
            "calls": calls, "distinct_masks": len(uses),
            "old_s": round(seconds["old"], 2), "new_s": round(seconds["new"], 2),
            "new_per_call_s": round(seconds["new_per_call"], 2),
            "speedup": round(speedup, 2), "speedup_per_call": round(seconds["old"] / seconds["new_per_call"], 2),
            "target_speedup": TARGET, "max_abs_difference": worst, "tolerance": TOLERANCE,
            "blas_one_thread": _blas_controller() is not None, "machine": machine_info()}
    print(f"ROAD imputation at {h}x{w}, {args.patch}-px patches: {calls} calls ({len(uses)} distinct masks), "
          f"{args.steps} steps, {args.n_random} random orders")
    print(f"  old (splu per call)      {seconds['old']:8.2f} s")
    print(f"  new (faithfulness path)  {seconds['new']:8.2f} s   {speedup:6.2f}x   (target >= {TARGET:g}x)")
    print(f"  new, per call            {seconds['new_per_call']:8.2f} s   {rows['speedup_per_call']:6.2f}x")
    print(f"  max |difference|         {worst:.2e}   (tolerance {TOLERANCE:g})")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
