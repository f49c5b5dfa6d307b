"""A cache of per-frame attributions, content-addressed: the key holds everything the result
depends on (checkpoint hash, input size, IG settings, the frame index, the running hash of the
frames from the sequence start through the frame, and the frame's ground-truth target where the
target needs one), so a rerun or a later analysis does not recompute, and changed frames,
weights or settings never hit a stale entry.

Layout: ``ROOT/<model and settings key>/<frame:06d>-<content key>.npz``.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from avo_xai.attribution.result import FrameAttribution

# 2: the engine integrates after the first convolution (float32 rounding differs)
# 3: content-addressed (running hash of the frames instead of the sequence path and frame count)
# 4: methods other than IG; --tolerance also bounds the quadrature error
CACHE_VERSION = 4


class AttributionCache:
    def __init__(self, root: str | os.PathLike | None = None) -> None:
        if root is None:
            from avo_xai.data.builtin import cache_dir

            root = cache_dir() / "attributions"
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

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
        }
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
        p = self.path(engine, stack, frame, T_star)
        if p is not None and p.is_file():
            try:
                fa = FrameAttribution.load(p)
            except Exception:  # a damaged entry is recomputed, never trusted
                fa = None
            if fa is not None and fa.frame == frame:
                self.hits += 1
                return fa
        self.misses += 1
        return None

    def put(self, engine, stack, fa: FrameAttribution, T_star=None) -> None:
        p = self.path(engine, stack, fa.frame, T_star)
        if p is None:
            return
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp.npz")
        fa.save(tmp)
        os.replace(tmp, p)
