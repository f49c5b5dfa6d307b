"""Saliency: integrated gradients of several models over one frame range, with one colour scale
shared across frames and models, side-by-side overlay panels and an animation."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import IGSettings, SequenceExplainer
from avo_xai.attribution.result import AttributionResult
from avo_xai.data.kitti import KittiSequence
from avo_xai.inference.frames import FrameStack
from avo_xai.models.checkpoint import Checkpoint
from avo_xai.models.vonet import VONet
from avo_xai.viz.overlay import red_overlay, shared_clip, side_by_side, signed_overlay, to_native

CLIP_PERCENTILE = 99.0


@dataclass
class SaliencyRun:
    """Attributions of every model over one range, plus what is needed to draw them."""

    sequence: KittiSequence
    frames: range
    settings: IGSettings
    results: dict[str, AttributionResult]
    checkpoints: dict[str, Checkpoint]
    data_label: str = ""
    seconds: dict[str, float] = field(default_factory=dict)
    cache_hits: int = 0

    @property
    def models(self) -> list[str]:
        return list(self.results)

    def clip(self, which: str = "combined", percentile: float = CLIP_PERCENTILE) -> float:
        """One percentile clip over every frame of every model (maps at native resolution are
        upsampled copies, so the input-size maps give the same percentile)."""
        return shared_clip([np.abs(r.saliency_stack(which)) for r in self.results.values()], percentile)

    def overlay(self, model: str, frame: int, clip: float, which: str = "combined") -> np.ndarray:
        rgb = self.sequence.load_rgb(frame)
        draw = signed_overlay if which == "signed" else red_overlay
        return draw(rgb, self.results[model].frame(frame).saliency(which), clip)

    def panel(self, frame: int, clip: float, which: str = "combined") -> np.ndarray:
        """Side-by-side overlays of all models for one frame, on the frame itself."""
        rgb = self.sequence.load_rgb(frame)
        tiles = [(f"frame {frame}", rgb)]
        draw = signed_overlay if which == "signed" else red_overlay
        for name, res in self.results.items():
            tiles.append((f"{name}  ({res.method}, {self.settings.target_name}, {self.settings.baseline_name} baseline)",
                          draw(rgb, res.frame(frame).saliency(which), clip)))
        return side_by_side(tiles)

    def native_saliency(self, model: str, frame: int, which: str = "combined") -> np.ndarray:
        return to_native(self.results[model].frame(frame).saliency(which), self.sequence.image_size)


def run_saliency(models: dict[str, tuple[VONet, Checkpoint]], sequence: KittiSequence, frames: range,
                 settings: IGSettings = IGSettings(), cache: AttributionCache | None = None,
                 data_label: str = "", progress: bool = True, method="ig", labels=None) -> SaliencyRun:
    """Attribute every frame of ``frames`` for every model (context from frame 0) by ``method``
    (a name or a method object; ``labels(frame, size)``: segmentation ids, for ablation)."""
    results, seconds = {}, {}
    T_star = None
    if settings.target == "loss" and sequence.has_ground_truth:
        rel = sequence.relative_poses()
        T_star = {t: torch.as_tensor(rel[t - 1], dtype=torch.float32)[None] for t in frames}
    stacks: dict[tuple[int, int], FrameStack] = {}
    hits0 = cache.hits if cache is not None else 0
    for name, (model, ckpt) in models.items():
        t0 = time.perf_counter()
        size = tuple(ckpt.input_size)
        if size not in stacks:
            stacks[size] = FrameStack.load(sequence, range(frames.stop), size, progress)
        engine = SequenceExplainer(model, ckpt, settings, name=name, method=method, labels=labels)
        context = engine.context(stacks[size])
        results[name] = engine.explain(stacks[size], frames, context=context, T_star=T_star, cache=cache,
                                       progress=progress, data_label=data_label)
        seconds[name] = time.perf_counter() - t0
    hits = (cache.hits - hits0) if cache is not None else 0
    return SaliencyRun(sequence=sequence, frames=frames, settings=settings, results=results,
                       checkpoints={n: c for n, (_, c) in models.items()}, data_label=data_label,
                       seconds=seconds, cache_hits=hits)


def write_saliency(run: SaliencyRun, out, source, animation: str = "gif", which: str = "combined",
                   segmentation=None, trust=None) -> Path:
    """The saliency result folder: attributions (NPZ per frame), PNG panels at native resolution,
    an animation, completeness and moving-object tables, manifest and report; with ``trust`` (a
    :class:`~avo_xai.analyses.trust.TrustResult`) its folder as ``trust/``, linked from the report."""
    import pandas as pd

    from avo_xai._fs import atomic_dir
    from avo_xai.analyses.moving import moving_share, moving_summary
    from avo_xai.report.html import render_report
    from avo_xai.report.sections import sections
    from avo_xai.results import build_manifest, checkpoint_record, write_manifest
    from avo_xai.viz.overlay import write_animation, write_png

    with atomic_dir(out) as tmp:
        for name, res in run.results.items():
            res.save(tmp / name)
        clip = run.clip(which)
        (tmp / "panels").mkdir()
        panels = []
        for t in run.frames:
            img = run.panel(t, clip, which)
            write_png(tmp / "panels" / f"{t:06d}.png", img)
            panels.append(img)
        write_animation(tmp / f"saliency.{animation}", panels, fps=5.0)
        comp = pd.concat([r.completeness_table() for r in run.results.values()], ignore_index=True)
        comp.to_csv(tmp / "completeness.csv", index=False)
        moving_origin = ""
        if segmentation is not None:
            per_frame = pd.concat([moving_share(r, segmentation.moving) for r in run.results.values()],
                                  ignore_index=True)
            per_frame.to_csv(tmp / "moving_share.csv", index=False)
            moving_summary(per_frame).to_csv(tmp / "moving_share_summary.csv", index=False)
            from avo_xai.analyses.moving import moving_differences

            moving_differences(per_frame).to_csv(tmp / "moving_share_differences.csv", index=False)
            moving_origin = segmentation.moving_origin
        timings = {n: {"seconds": round(s, 2), "seconds_per_frame": round(s / max(len(run.frames), 1), 3),
                       "context_seconds": round(run.results[n].context_seconds, 2)} for n, s in run.seconds.items()}
        params = {"seq": run.sequence.seq, "frames": f"{run.frames.start}:{run.frames.stop}",
                  "camera": run.sequence.camera, "map": which, "clip_percentile": CLIP_PERCENTILE,
                  "clip_value": clip, **run.settings.to_dict()}
        manifest = build_manifest("saliency", params,
                                  checkpoints={n: checkpoint_record(c) for n, c in run.checkpoints.items()},
                                  data={"source": source.label, "root": str(source.root),
                                        "native_size": list(run.sequence.image_size)},
                                  extra={"timings": timings, "cache_hits": run.cache_hits,
                                         "moving_origin": moving_origin, "models": run.models,
                                         "methods": sorted({r.method for r in run.results.values()})})
        write_manifest(tmp, manifest)
        if trust is not None:
            from avo_xai.analyses.trust import write_trust

            write_trust(trust, tmp / "trust", source)
        render_report(tmp / "report.html", f"Saliency: sequence {run.sequence.seq}, frames "
                      f"{run.frames.start}:{run.frames.stop}", sections(tmp),
                      subtitle=f"{', '.join(run.models)} on {source.label}")
    return Path(out)
