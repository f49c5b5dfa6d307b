"""A cache of per-frame attributions keyed by everything that determines them (checkpoint hash,
data, frame, target, baseline, steps, seed), so a rerun or a later analysis does not recompute."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from avo_xai.attribution.result import FrameAttribution

CACHE_VERSION = 2  # 2: the engine integrates after the first convolution (float32 rounding differs)


class AttributionCache:
    def __init__(self, root: str | os.PathLike | None = None) -> None:
        if root is None:
            from avo_xai.data.builtin import cache_dir

            root = cache_dir() / "attributions"
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

    def _key(self, engine, stack) -> str:
        s = engine.settings
        seq = stack.sequence
        ident = {
            "v": CACHE_VERSION, "sha": engine.ckpt.sha256, "seq_dir": str(Path(seq.seq_dir).resolve()),
            "camera": seq.camera, "n_frames": seq.n_frames, "size": list(stack.size), "target": s.target,
            "baseline": s.baseline, "steps": s.steps, "tolerance": s.tolerance, "max_steps": s.max_steps,
            "seed": s.seed,
        }
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:24]

    def path(self, engine, stack, frame: int) -> Path:
        return self.root / self._key(engine, stack) / f"{frame:06d}.npz"

    def get(self, engine, stack, frame: int) -> FrameAttribution | None:
        p = self.path(engine, stack, frame)
        if p.is_file():
            try:
                fa = FrameAttribution.load(p)
            except Exception:  # a damaged entry is recomputed, never trusted
                return None
            self.hits += 1
            return fa
        self.misses += 1
        return None

    def put(self, engine, stack, fa: FrameAttribution) -> None:
        p = self.path(engine, stack, fa.frame)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp.npz")
        fa.save(tmp)
        os.replace(tmp, p)
