"""ROAD's fills solved in worker processes while the main process runs the model.

The cell solver of :mod:`avo_xai.trust.road` is bound by Python and single-threaded, and a ROAD
frame solves hundreds of masks, so on a machine with several cores the masks of a frame are
split over forked workers, in the order the curves will ask for them. A fill is a pure function
of the image and the mask, so the curves are the same as when solved inline (the noise is still
drawn in the main process, in the same order). Forked, not spawned: a spawned worker would import
the whole package (torch included) before its first mask; the workers never touch torch.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Iterator, Sequence

import numpy as np

from avo_xai.trust.road import _anchored_fill

#: masks a task: enough that a task's round trip costs little beside its solves
MASKS_PER_TASK = 24
#: below this many masks a frame, solving inline is faster than shipping the work
MIN_MASKS = 2 * MASKS_PER_TASK

FillKey = tuple[int, bytes]  # (image of the pair, packed mask), as RoadFills keys them


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


_FRAME: dict = {}  # the pair and patch of the frame being solved, set before the workers fork


def _start_worker() -> None:
    """One BLAS thread a worker (the solver makes many small dense calls)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(1, user_api="blas")


def _unpack(packed: bytes, h: int, w: int) -> np.ndarray:
    return np.unpackbits(np.frombuffer(packed, np.uint8), count=h * w).reshape(h, w).astype(bool)


def _solve_task(keys: list[FillKey]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The fills (unanchored pixels, values) of masks of the frame the worker was forked with."""
    x, patch = _FRAME["x"], _FRAME["patch"]
    h, w = x.shape[2:]
    return [_anchored_fill(x[i], _unpack(packed, h, w), patch) for i, packed in keys]


def solve_fills(x: np.ndarray, patch: int, keys: Sequence[FillKey],
                workers: int | None = None) -> Iterator[tuple[FillKey, tuple[np.ndarray, np.ndarray]]]:
    """(key, (unanchored mask, values)) of every key of the pair ``x`` (2, C, H, W), in the order
    given, solved ahead by ``workers`` forked processes (None: every core; inline with one, few
    keys, or where fork is not available). The workers are forked for the frame, so that they
    inherit the pair and the solver's constants instead of receiving them."""
    h, w = x.shape[2:]
    workers = available_cores() if workers is None else int(workers)
    if workers <= 1 or len(keys) < MIN_MASKS or "fork" not in multiprocessing.get_all_start_methods():
        for i, packed in keys:
            yield (i, packed), _anchored_fill(x[i], _unpack(packed, h, w), patch)
        return
    tasks = [list(keys[k:k + MASKS_PER_TASK]) for k in range(0, len(keys), MASKS_PER_TASK)]
    _FRAME.update(x=x, patch=patch)
    try:
        with multiprocessing.get_context("fork").Pool(workers, initializer=_start_worker) as pool:
            for chunk, fills in zip(tasks, pool.imap(_solve_task, tasks)):
                yield from zip(chunk, fills)
    finally:
        _FRAME.clear()
