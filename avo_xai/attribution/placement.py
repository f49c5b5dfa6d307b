"""IG's path points placed by a fit to the model (``--rule fitted``), made once per model and kept.

The error of an n-point rule on these networks' integrands falls about as C / n (every unit that
switches along the path puts a kink or a jump into it; :mod:`avo_xai.attribution.quadrature`), so
what a fit can learn from a few frames of a model is where the integrand varies, how large C is,
and how the nested rule's difference relates to its error. :func:`fit_placement` samples the
integrand ``(x - b) * grad F(b + a (x - b))`` of each fit frame at the 108 points of the nested
midpoint rule (:data:`FIT_RULE`) and finds, from those samples alone:

- the density of path points: in each of :data:`BINS` equal parts of the path, the cube root of
  the integrand's variance rate (the density that minimises the error of a random-walk-like
  integrand), mixed with the uniform one (:data:`FLOOR`) so that no part is starved;
- the error constant C: 36 times the relative L2 error of the 36-point level against the
  108-point one, median over the frames;
- the estimate factor: the error of the 36-point level over its difference to the 12-point
  level, median over the frames (about 1 / sqrt(10) where the error behaves like noise).

:class:`FittedPlacement` integrates with those: the path in u, ``a = G(u)`` with G the inverse
distribution of the density, is cut into cells, and each cell carries a 1-point and a 3-point
midpoint rule (the 1-point rule's point is the middle one of the three), so the error estimate
(the estimate factor times the difference) costs no evaluation. For a tolerance it starts with as
many cells as the error constant says the tolerance needs (times :data:`MARGIN`) and, while the
estimate is above the tolerance, refines the cell whose difference is largest (its m points
become 3m, the old ones kept): the points go where this frame's integrand needs them, a few at a
time, rather than tripling them all. The estimate is an estimate, not a bound, as the nested
rule's is.

A placement is keyed by the checkpoint's sha256, the target, the baseline, the input size and a
digest of the weights the model runs with, and kept as a small JSON file beside the attribution
cache (:class:`PlacementStore`), so that it is fitted once per model and reused by every run
after. The frames it is fitted on are those of the first run that needs it (evenly spaced over
its range), so two machines can hold slightly different placements of one model: each meets the
tolerance, and the attribution cache's key holds the placement's digest, so that an entry made
with one is never taken for the other's.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from avo_xai._fs import exclusive_lock
from avo_xai.attribution.quadrature import NestedMidpoint
from avo_xai.errors import AvoXaiError

PLACEMENT_VERSION = 1
#: the rule whose 108 points sample each fit frame (levels 4, 12, 36, 108 nested in them)
FIT_RULE = NestedMidpoint(base=4, power=1.5)
FIT_LEVEL = 3
#: the frames a fit samples (evenly spaced over the first range it is asked for)
FIT_FRAMES = 3
BINS = 16
#: the share of the uniform density mixed into the fitted one
FLOOR = 0.3
#: the first pass takes the cells the error constant says the tolerance needs, this many times over
#: (1: the refinement of the cells that need it does the rest, which is cheaper than more cells)
MARGIN = 1.0
FILE_SUFFIX = ".placement.json"


def fit_nodes() -> tuple[np.ndarray, np.ndarray]:
    """The fit's sample points on [0, 1] in increasing order and their weights (summing to 1)."""
    n = FIT_RULE.level_size(FIT_LEVEL)
    a, w = FIT_RULE.nodes(n)
    return a, w / n


@dataclass(frozen=True)
class FrameProfile:
    """What a fit keeps of one frame's integrand: the squared change between neighbouring
    samples (relative to the squared norm of the 108-point IG) and the interval each spans, the
    relative error of the 36-point level against the 108-point one and its difference to the
    12-point level."""

    frame: int
    lo: np.ndarray
    hi: np.ndarray
    change: np.ndarray
    error_36: float
    difference_36: float


class ProfileAccumulator:
    """Streams one frame's integrand at :func:`fit_nodes` (in order, any batches) into a
    :class:`FrameProfile`, holding one sample and three running sums, never all of them."""

    def __init__(self, frame: int) -> None:
        self.frame = frame
        self.a, self.w = fit_nodes()
        self.seen = 0
        self._last: np.ndarray | None = None
        self._change: list[float] = []
        self._sums: dict[int, np.ndarray | float] = {1: 0.0, 3: 0.0, 9: 0.0}

    def add(self, maps: np.ndarray) -> None:
        """The next samples, (B, ...) float: the integrand (the attribution map's shape) at the
        next B points of :func:`fit_nodes`."""
        maps = np.asarray(maps, dtype=np.float64)
        for v in maps.reshape(len(maps), -1):
            i = self.seen
            if i >= len(self.a):
                raise AvoXaiError(f"the fit takes {len(self.a)} samples a frame, got more")
            if self._last is not None:
                self._change.append(float(np.sum((v - self._last) ** 2)))
            for stride in self._sums:  # the 108-, 36- and 12-point levels (i = 3j + 1, 9k + 4)
                if i % stride == stride // 2:
                    self._sums[stride] = self._sums[stride] + stride * self.w[i] * v
            self._last = v
            self.seen += 1

    def profile(self) -> FrameProfile:
        if self.seen != len(self.a):
            raise AvoXaiError(f"the fit takes {len(self.a)} samples a frame, got {self.seen}")
        fine, mid, coarse = (np.asarray(self._sums[s], dtype=np.float64) for s in (1, 3, 9))
        norm2 = float(np.sum(fine ** 2))
        scale = 1.0 / norm2 if norm2 > 0 else 0.0
        # the 36-point level against the 108-point one: the finer level's own error is a third of
        # the coarser's and shares part of it, so the distance is close to the coarser's error
        err = math.sqrt(float(np.sum((mid - fine) ** 2)) * scale)
        diff = math.sqrt(float(np.sum((mid - coarse) ** 2)) * scale)
        return FrameProfile(frame=self.frame, lo=self.a[:-1].copy(), hi=self.a[1:].copy(),
                            change=np.asarray(self._change) * scale, error_36=err, difference_36=diff)


def _significant(x: float, digits: int = 4) -> float:
    return float(f"{x:.{digits}g}")


@dataclass(frozen=True)
class FittedPlacement:
    """A density of path points and the error model fitted to one model (see the module).

    ``density``: per equal part of the path in a, mean 1; ``error_constant``: C, the relative
    error of an n-point rule is about C / n; ``estimate_factor``: error over the difference of a
    3-point and 1-point rule; ``fit_frames`` and ``fit_points``: what it was fitted on; ``key``:
    what it was fitted for (checkpoint sha256, target, baseline, input size)."""

    density: tuple[float, ...]
    error_constant: float
    estimate_factor: float
    fit_frames: tuple[int, ...] = ()
    fit_points: int = 0
    key: dict = field(default_factory=dict)
    version: int = PLACEMENT_VERSION

    def __post_init__(self) -> None:
        d = np.asarray(self.density, dtype=np.float64)
        if d.ndim != 1 or len(d) < 1 or not np.all(np.isfinite(d)) or np.any(d <= 0):
            raise AvoXaiError("a fitted placement needs a positive density on each part of the path")
        if not (np.isfinite(self.error_constant) and self.error_constant >= 0):
            raise AvoXaiError(f"a fitted placement needs an error constant >= 0, not {self.error_constant}")
        if not (np.isfinite(self.estimate_factor) and self.estimate_factor > 0):
            raise AvoXaiError(f"a fitted placement needs an estimate factor > 0, not {self.estimate_factor}")

    # -- identity ------------------------------------------------------------------------------
    @property
    def digest(self) -> str:
        """A hash of what the points and the estimate depend on."""
        what = {"v": self.version, "density": list(self.density), "C": self.error_constant,
                "c": self.estimate_factor}
        return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:12]

    @property
    def name(self) -> str:
        return f"fitted-placement({self.digest})"

    # -- the points ------------------------------------------------------------------------------
    def _cdf(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rho = np.asarray(self.density, dtype=np.float64)
        rho = rho / rho.mean()
        edges = np.linspace(0.0, 1.0, len(rho) + 1)
        cdf = np.concatenate([[0.0], np.cumsum(rho) / len(rho)])
        cdf[-1] = 1.0
        return edges, cdf, rho

    def warp(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Path positions ``a = G(u)`` and ``dG/du`` for u in [0, 1]: G the monotone cubic through
        the density's distribution at the parts' edges, so that dG/du is continuous (a jump in it
        would put a jump into every integrand, where the nested estimate can miss it)."""
        from scipy.interpolate import PchipInterpolator

        edges, cdf, _ = self._cdf()
        g = PchipInterpolator(cdf, edges)
        u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
        return np.clip(g(u), 0.0, 1.0), g.derivative()(u)

    def cell_nodes(self, lo: float, hi: float, m: int) -> tuple[np.ndarray, np.ndarray]:
        """The m-point midpoint rule on the cell [lo, hi] of u: positions a and weights (summing to
        the cell's share of the integral)."""
        u = lo + (np.arange(m) + 0.5) * (hi - lo) / m
        a, g = self.warp(u)
        return a, g * (hi - lo) / m

    def refinement(self, lo: float, hi: float, m: int) -> tuple[np.ndarray, np.ndarray]:
        """The points of the cell's 3m-point rule that its m-point rule lacks, with their weights
        in the 3m-point rule (its m points are its points 3j + 1)."""
        a, w = self.cell_nodes(lo, hi, 3 * m)
        keep = np.arange(3 * m) % 3 != 1
        return a[keep], w[keep]

    def cells_for(self, tolerance: float, safety: float = 1.0, max_steps: int = 400) -> int:
        """The cells of the first pass for ``tolerance`` (3 points each): as many as the error
        constant says reach it (``MARGIN`` of it), within ``max_steps``."""
        most = max(1, int(max_steps) // 3)
        if tolerance <= 0:
            return most
        return int(min(most, max(1, math.ceil(MARGIN * self.error_constant * safety / (3.0 * tolerance)))))

    # -- integration -----------------------------------------------------------------------------
    def integrate(self, evaluate: Callable, norm: Callable, tolerance: float | None = None, safety: float = 1.0,
                  max_steps: int = 400, cells: int | None = None):
        """The integral of f over [0, 1] by this placement.

        ``evaluate(alphas, weights, groups, n_groups)`` returns, for each of ``n_groups`` groups,
        the sum of ``weights[i] * f(alphas[i])`` over the points ``i`` of the group (arrays or
        tensors that add, subtract and scale); ``norm(x)`` is the L2 norm of such a sum as the
        error is measured (an attribution map's). With a ``tolerance``: refine, as the module
        says, until ``safety`` times the estimated relative error is within it or the next
        refinement would pass ``max_steps`` points; without one, ``cells`` cells of 3 points.

        Returns (integral, estimated relative error, points evaluated)."""
        b = cells if tolerance is None else self.cells_for(tolerance, safety, max_steps)
        if b is None or b < 1:
            raise AvoXaiError("give a tolerance or a number of cells (at least 1)")
        edges = np.linspace(0.0, 1.0, b + 1)
        mid = [self.cell_nodes(edges[i], edges[i + 1], 1) for i in range(b)]
        new = [self.refinement(edges[i], edges[i + 1], 1) for i in range(b)]
        alphas = np.concatenate([m[0] for m in mid] + [n[0] for n in new])
        weights = np.concatenate([m[1] for m in mid] + [n[1] for n in new])
        groups = np.concatenate([np.arange(b), np.repeat(np.arange(b, 2 * b), 2)])
        sums = evaluate(alphas, weights, groups, 2 * b)
        points = 3 * b
        # each cell: [lo, hi, points, its share of the integral, the change at its last refinement]
        cell = []
        for i in range(b):
            coarse = sums[i]
            fine = coarse * (1.0 / 3.0) + sums[b + i]
            cell.append([edges[i], edges[i + 1], 3, fine, fine - coarse])
        sizes = [norm(c[4]) for c in cell]
        while True:
            total = _sum([c[3] for c in cell])
            scale = max(float(norm(total)), 1e-30)
            estimate = self.estimate_factor * float(norm(_sum([c[4] for c in cell]))) / scale
            if tolerance is None or safety * estimate <= tolerance:
                break
            k = int(np.argmax(sizes))
            lo, hi, m, share, _ = cell[k]
            if points + 2 * m > max_steps:
                break
            a, w = self.refinement(lo, hi, m)
            (extra,) = evaluate(a, w, np.zeros(len(a), dtype=int), 1)
            fine = share * (1.0 / 3.0) + extra
            cell[k] = [lo, hi, 3 * m, fine, fine - share]
            sizes[k] = norm(cell[k][4])
            points += 2 * m
        return total, estimate, points

    # -- storage ---------------------------------------------------------------------------------
    def to_json(self) -> dict:
        d = asdict(self)
        d["density"], d["fit_frames"] = list(self.density), list(self.fit_frames)
        d["digest"] = self.digest
        return d

    @classmethod
    def from_json(cls, d: dict) -> FittedPlacement:
        if not isinstance(d, dict) or d.get("version") != PLACEMENT_VERSION:
            raise AvoXaiError("not a fitted placement of this version")
        return cls(density=tuple(float(x) for x in d["density"]), error_constant=float(d["error_constant"]),
                   estimate_factor=float(d["estimate_factor"]), fit_frames=tuple(int(x) for x in d["fit_frames"]),
                   fit_points=int(d["fit_points"]), key=dict(d.get("key") or {}))


def _sum(xs: Sequence):
    total = xs[0]
    for x in xs[1:]:
        total = total + x
    return total


def fit_placement(profiles: Sequence[FrameProfile], key: dict | None = None, bins: int = BINS,
                  floor: float = FLOOR) -> FittedPlacement:
    """The placement of a model from its fit frames' profiles (see the module)."""
    if not profiles:
        raise AvoXaiError("a placement is fitted on at least one frame")
    edges = np.linspace(0.0, 1.0, bins + 1)
    change, length = np.zeros(bins), np.zeros(bins)
    for p in profiles:
        k = np.clip(np.searchsorted(edges, 0.5 * (p.lo + p.hi), side="right") - 1, 0, bins - 1)
        np.add.at(change, k, p.change)
        np.add.at(length, k, p.hi - p.lo)
    rate = np.where(length > 0, change / np.maximum(length, 1e-300), np.nan)
    if not np.any(rate > 0):
        rho = np.ones(bins)  # an integrand that does not change: any placement is exact
    else:
        rate = np.where(np.isfinite(rate), rate, np.nanmean(rate))
        rho = np.cbrt(np.maximum(rate, 0.0))
        rho = rho / rho.mean()
        rho = (1.0 - floor) * rho + floor
    rho = rho / rho.mean()
    errors = [36.0 * p.error_36 for p in profiles]
    factors = [p.error_36 / p.difference_36 for p in profiles if p.difference_36 > 0 and p.error_36 > 0]
    return FittedPlacement(density=tuple(_significant(float(x)) for x in rho),
                           error_constant=_significant(float(np.median(errors))),
                           estimate_factor=_significant(float(np.median(factors)) if factors
                                                        else NestedMidpoint().estimate_factor),
                           fit_frames=tuple(int(p.frame) for p in profiles), fit_points=len(fit_nodes()[0]),
                           key=dict(key or {}))


def fit_frames(frames: range, count: int = FIT_FRAMES) -> list[int]:
    """``count`` frames evenly spaced over ``frames`` (all of them where there are fewer)."""
    n = len(frames)
    if n <= count:
        return list(frames)
    return [frames[int((k + 0.5) * n / count)] for k in range(count)]


def placement_key(sha256: str, target: str, baseline: str, size: Iterable[int], weights: str | None = None) -> dict:
    """What a placement is kept under: the model's checkpoint, target, baseline and input size,
    and a digest of the weights it runs with (a copy changed in memory, as the sanity check's
    randomised ones that keep the trained checkpoint's record, gets a placement of its own)."""
    return {"sha256": sha256, "target": target, "baseline": baseline, "size": [int(s) for s in size],
            "weights": weights, "version": PLACEMENT_VERSION}


def weights_digest(model) -> str | None:
    """A hash of a torch model's parameters and buffers (None for a model that is not a module)."""
    state = getattr(model, "state_dict", None)
    if not callable(state):
        return None
    import torch

    h = hashlib.sha256()
    for name, t in sorted(state().items()):
        if isinstance(t, torch.Tensor):
            a = t.detach().cpu().contiguous()
            h.update(f"{name}{tuple(a.shape)}{a.dtype}".encode())
            if a.numel():
                h.update(a.view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


class PlacementStore:
    """Fitted placements as JSON files in one folder (beside the attribution cache), one per key.
    A store that cannot be written keeps placements in memory for the run, with one warning."""

    def __init__(self, root: str | os.PathLike | None = None) -> None:
        if root is None:
            from avo_xai.data.builtin import cache_dir

            root = cache_dir() / "attributions" / "placements"
        self.root = Path(root)
        self._memory: dict[str, FittedPlacement] = {}
        self.disabled: str | bool = False

    @staticmethod
    def file_name(key: dict) -> str:
        return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24] + FILE_SUFFIX

    def get(self, key: dict) -> FittedPlacement | None:
        """The placement kept under ``key``, or None; a damaged or foreign file is ignored (and
        fitted again)."""
        name = self.file_name(key)
        if name in self._memory:
            return self._memory[name]
        path = self.root / name
        if not path.is_file():
            return None
        try:
            found = FittedPlacement.from_json(json.loads(path.read_text()))
        except (OSError, ValueError, KeyError, TypeError, AvoXaiError):
            return None
        return found if found.key == key else None

    def put(self, placement: FittedPlacement) -> None:
        name = self.file_name(placement.key)
        self._memory[name] = placement
        if self.disabled:
            return
        tmp = self.root / f".{name}.{os.getpid()}.tmp"
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(placement.to_json(), indent=1))
            os.replace(tmp, self.root / name)
        except OSError as err:
            with contextlib.suppress(OSError):
                tmp.unlink()
            self.disabled = (f"cannot write fitted placements to {self.root} ({err.strerror or type(err).__name__}); "
                             "the placement is kept for this run only and fitted again by the next")
            warnings.warn(self.disabled, stacklevel=3)

    @contextlib.contextmanager
    def locked(self, key: dict):
        """One fit at a time per key across processes (parallel shards): the second waits and
        then finds the first one's placement."""
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fh = open(self.root / f".{self.file_name(key)}.lock", "w")
        except OSError:  # an unwritable cache: fits may repeat, their results agree
            yield
            return
        with fh, exclusive_lock(fh):
            yield


__all__ = ["BINS", "FIT_FRAMES", "FLOOR", "MARGIN", "FittedPlacement", "FrameProfile", "PlacementStore",
           "ProfileAccumulator", "fit_frames", "fit_nodes", "fit_placement", "placement_key", "weights_digest"]
