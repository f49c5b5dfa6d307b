"""A cache of per-frame attributions, content-addressed: the key holds everything the result
depends on (checkpoint hash, input size, IG settings, the frame index, the running hash of the
frames from the sequence start through the frame, and the frame's ground-truth target where the
target needs one), so a rerun or a later analysis does not recompute, and changed frames,
weights or settings never hit a stale entry.

Layout: ``ROOT/<model and settings key>/<frame:06d>-<content key>.npz``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np

from avo_xai.attribution.quadrature import rule_identity
from avo_xai.attribution.result import FrameAttribution

# 2: the engine integrates after the first convolution (float32 rounding differs)
# 3: content-addressed (running hash of the frames instead of the sequence path and frame count)
# 4: methods other than IG; --tolerance also holds the estimated quadrature error
# 5: the target covariance in the key; users' models keyed by what they compute
CACHE_VERSION = 5


def entry_problem(fa: FrameAttribution, frame: int, size: tuple[int, int]) -> str | None:
    """Why a stored attribution cannot stand for ``frame`` at input ``size`` (None: it can)."""
    if fa.frame != frame:
        return f"it is frame {fa.frame}'s"
    for name in ("prev", "cur"):
        m = getattr(fa, name)
        if m.dtype != np.float32 or m.shape != (3, *size):
            return f"its {name} map is {m.dtype} {m.shape}, not float32 {(3, *size)}"
        if not np.isfinite(m).all():
            return f"its {name} map is not finite"
    # delta is NaN for methods without the completeness property, never infinite
    if not (np.isfinite(fa.f_input) and np.isfinite(fa.f_baseline)) or np.isinf(fa.delta) or fa.steps < 1:
        return "its scalars are not finite"
    return None


def _array_hash(a) -> str | None:
    if a is None:
        return None
    arr = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
    return hashlib.sha256(f"{arr.shape}".encode() + arr.tobytes()).hexdigest()[:16]


class AttributionCache:
    def __init__(self, root: str | os.PathLike | None = None) -> None:
        if root is None:
            from avo_xai.data.builtin import cache_dir

            root = cache_dir() / "attributions"
        self.root = Path(root)
        self.hits = 0
        self.misses = 0
        self.disabled: str | bool = False  # why writing stopped (an unwritable cache), or False

    @staticmethod
    def _model_key(engine, stack) -> str | None:
        """Key of the explained model and the IG settings; None for a checkpoint without a file
        hash (weights held only in memory cannot be told apart, so they are never cached)."""
        s = engine.settings
        if not engine.ckpt.sha256 or s.target_name is None or s.baseline_name is None:
            return None  # unnamed callables or tensors cannot be told apart either
        if getattr(engine, "labels", None) is not None:
            return None  # segmentation features: the masks are not part of the key
        ident = {
            "v": CACHE_VERSION, "sha": engine.ckpt.sha256, "size": list(stack.size), "target": s.target_name,
            "baseline": s.baseline_name, "steps": s.steps, "tolerance": s.tolerance, "max_steps": s.max_steps,
            "seed": s.seed, "method": getattr(engine, "method_params", {"name": "ig"}),
            # the factor changes where a tolerance stops (the default's keys predate it)
            **({"tolerance_safety": s.tolerance_safety}
               if s.tolerance is not None and getattr(s, "tolerance_safety", 1.0) != 1.0 else {}),
            # the loss target reads it, and a model's card may take it from a file of its own
            "target_cov": _array_hash(getattr(engine.ckpt, "target_cov", None)),
        }
        named = getattr(engine, "rule_identity", None)  # a fitted placement's digest comes from the engine
        rule = named() if callable(named) else rule_identity(getattr(s, "resolved_rule", "gausslegendre"))
        if rule is not None:  # the rule and its points (the default rule's keys predate the choice)
            ident["rule"] = rule
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:24]

    @staticmethod
    def _content_key(stack, frame: int, T_star=None) -> str:
        """Key of frame ``frame``'s input: the frames 0..frame (the pair and the recurrent state
        before it) and the target's ground truth, if any."""
        m = hashlib.sha256(stack.running_hash(frame).encode())
        if T_star is not None:
            t = np.ascontiguousarray(np.asarray(T_star.detach().cpu() if hasattr(T_star, "detach") else T_star))
            m.update(f"T*{t.shape}{t.dtype.str}".encode())
            m.update(t.data)
        return m.hexdigest()[:32]

    def path(self, engine, stack, frame: int, T_star=None) -> Path | None:
        model = self._model_key(engine, stack)
        if model is None:
            return None
        return self.root / model / f"{frame:06d}-{self._content_key(stack, frame, T_star)}.npz"

    def get(self, engine, stack, frame: int, T_star=None) -> FrameAttribution | None:
        """The cached attribution of ``frame``, or None (then counted as a miss, to compute).

        What is read is checked before it is used: a damaged file, another frame's entry, maps of
        another size or dtype, or maps and scalars that are not finite are recomputed (and
        counted as computed), never trusted."""
        p = self.path(engine, stack, frame, T_star)
        if p is not None and p.is_file():
            try:
                fa = FrameAttribution.load(p)
            except Exception:  # a damaged entry is recomputed, never trusted
                fa = None
            if fa is not None and entry_problem(fa, frame, tuple(stack.size)) is None:
                fa.cached = True
                self.hits += 1
                return fa
        self.misses += 1
        return None

    def put(self, engine, stack, fa: FrameAttribution, T_star=None) -> None:
        """Store ``fa``; a cache that cannot be written (read-only, a file where a folder should
        be) is switched off for the rest of the run with one warning, and the work goes on."""
        if self.disabled:
            return
        p = self.path(engine, stack, fa.frame, T_star)
        if p is None:
            return
        tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp.npz")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            fa.save(tmp)
            os.replace(tmp, p)
        except OSError as err:
            with contextlib.suppress(OSError):
                tmp.unlink()
            self.write_failed(err, p)

    def write_failed(self, err: OSError, path: Path) -> None:
        """Stop writing after ``err`` (at ``path``), saying what is skipped: new entries are not
        stored, and the entries already there are still read."""
        self.disable(f"cannot write the attribution cache at {self.root} ({err.strerror or type(err).__name__}: "
                     f"{err.filename or path}); new attributions and states are not stored for the rest of this "
                     "run (what the cache already holds is still read)")

    def disable(self, why: str) -> None:
        if not self.disabled:
            self.disabled = why
            warnings.warn(why, stacklevel=3)
