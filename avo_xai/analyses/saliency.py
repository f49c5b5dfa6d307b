"""Saliency: attributions of several models over one frame range, with one colour scale shared
across frames and models, side-by-side overlay panels and an animation.

The work goes in shards (:mod:`avo_xai.attribution.shards`) through a runner, this process or a
Ray cluster (:mod:`avo_xai.cluster`); each frame's maps go to disk as they come, so that memory
does not grow with the number of frames, and every summary reads them back one at a time.
"""

from __future__ import annotations

import base64
import os
import shutil
import tempfile
import time
import warnings
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pandas as pd

from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings, completeness_warning
from avo_xai.attribution.result import AttributionResult, StoredFrames
from avo_xai.attribution.shards import (
    SHARD_FRAMES,
    ShardJob,
    context_task,
    light_checkpoint,
    plan_shards,
    run_shard,
)
from avo_xai.data.kitti import KittiSequence
from avo_xai.errors import ResultError
from avo_xai.report.folder import RERUN, Layout, ResultFolder
from avo_xai.report.html import Figure, Section, table
from avo_xai.trust.report import linked_trust
from avo_xai.report.writer import ResultWriter
from avo_xai.results import ResultKind, register_kind
from avo_xai.trust.input_dependence import flag_sentences, looks_section, probe_models
from avo_xai.viz.plots import image_sheet
from avo_xai.models.protocol import VOModel
from avo_xai.viz.overlay import StreamingClip, red_overlay, side_by_side, signed_overlay, to_native

CLIP_PERCENTILE = 99.0
#: the animation holds at most this many panels (evenly spaced over longer runs), so that its
#: memory and size do not grow with the run; every frame's panel is a file in ``panels/``
ANIMATION_FRAMES = 120
ANIMATION_MAX_WIDTH = 1600


@dataclass
class SaliencyRun:
    """Attributions of every model over one range, plus what is needed to draw them."""

    sequence: KittiSequence
    frames: range
    settings: AttributionSettings
    results: dict[str, AttributionResult]
    checkpoints: dict[str, object]
    data_label: str = ""
    seconds: dict[str, float] = field(default_factory=dict)
    cache_hits: int = 0
    xi: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)  # the models' estimates
    shards: list[dict] = field(default_factory=list)  # what each shard did (manifest)
    contexts: dict[str, dict] = field(default_factory=dict)  # how each model's shard starts were found
    runner: dict = field(default_factory=dict)
    wall_seconds: float = 0.0
    looks: pd.DataFrame | None = None  # does each model look? the input-dependence probes
    _clips: dict = field(default_factory=dict, repr=False)

    @property
    def models(self) -> list[str]:
        return list(self.results)

    @property
    def computed(self) -> int:
        return sum(len(s["computed"]) for s in self.shards)

    def clip(self, which: str = "combined", percentile: float = CLIP_PERCENTILE) -> float:
        """One percentile clip of |map| over every frame of every model (maps at native
        resolution are upsampled copies, so the input-size maps give the same percentile),
        reading one frame at a time."""
        key = (which, percentile)
        if key not in self._clips:
            n = sum(len(r.frames) * int(np.prod(r.input_size)) for r in self.results.values())
            acc = StreamingClip(n, percentile)
            for r in self.results.values():
                for fa in r.frames:
                    acc.add(np.abs(fa.saliency(which)))
            self._clips[key] = acc.value()
        return self._clips[key]

    def overlay(self, model: str, frame: int, clip: float, which: str = "combined") -> np.ndarray:
        rgb = self.sequence.load_rgb(frame)
        draw = signed_overlay if which == "signed" else red_overlay
        return draw(rgb, self.results[model].frame(frame).saliency(which), clip)

    def panel(self, frame: int, clip: float, which: str = "combined", captions: dict[str, str] | None = None) -> np.ndarray:
        """Side-by-side overlays of all models for one frame, on the frame itself; ``captions``:
        a line per model under its title (its estimate against the ground truth)."""
        rgb = self.sequence.load_rgb(frame)
        tiles = [(f"frame {frame}", rgb)]
        draw = signed_overlay if which == "signed" else red_overlay
        for name, res in self.results.items():
            title = f"{name}  ({res.method}, {self.settings.target_name}, {self.settings.baseline_name} baseline)"
            if captions and captions.get(name):
                title = f"{title}\n{captions[name]}"
            tiles.append((title, draw(rgb, res.frame(frame).saliency(which), clip)))
        return side_by_side(tiles)

    def native_saliency(self, model: str, frame: int, which: str = "combined") -> np.ndarray:
        return to_native(self.results[model].frame(frame).saliency(which), self.sequence.image_size)


def _ground_truth(sequence: KittiSequence, frames: range) -> dict[int, np.ndarray] | None:
    if not sequence.has_ground_truth:
        return None
    rel = sequence.relative_poses()
    return {t: np.asarray(rel[t - 1], np.float32)[None] for t in frames}


def run_saliency(models: dict[str, tuple[VOModel, object]], sequence: KittiSequence, frames: range,
                 settings: AttributionSettings = AttributionSettings(), cache: AttributionCache | None = None,
                 data_label: str = "", progress: bool = True, method="ig", labels=None, runner=None,
                 shard_frames: int = SHARD_FRAMES, workdir: str | Path | None = None,
                 device: str | None = None) -> SaliencyRun:
    """Attribute every frame of ``frames`` for every model (context from frame 0) by ``method``
    (a name or a method object; ``labels(frame, size)``: segmentation ids, for ablation).

    ``runner``: where the shards run (:func:`avo_xai.cluster.make_runner`; default this
    process); ``device``: where workers put the models (default: where they are). Each frame's
    maps go to ``workdir`` (default: a temporary folder removed with the run) as they come."""
    from avo_xai.cluster import SerialRunner

    t_run, t_wall = time.perf_counter(), time.time()
    runner = runner or SerialRunner()
    serial = isinstance(runner, SerialRunner)
    owner = _TemporaryFolder() if workdir is None else None
    workdir = owner.path if owner is not None else Path(workdir)
    T_star = _ground_truth(sequence, frames) if settings.target_name == "loss" else None
    cache_root = None if cache is None else str(cache.root)
    shards = plan_shards(list(models), sequence.seq, frames, shard_frames)
    handles = {name: runner.share(model) for name, (model, _) in models.items()}
    light = {name: light_checkpoint(ckpt) for name, (_, ckpt) in models.items()}
    ctx_args = [(handles[name], light[name], str(sequence.dataset.root), sequence.camera, sequence.seq,
                 [s for s in shards if s.model == name], settings, cache_root, name)
                for name in models]
    plans = {p.model: p for p in runner.map(context_task, ctx_args, weights=[1] * len(ctx_args),
                                            desc="context", progress=False)}
    jobs = [(ShardJob(shard=s, checkpoint=light[s.model], data_root=str(sequence.dataset.root),
                      camera=sequence.camera, settings=settings, start=plans[s.model].starts[s.start],
                      method=method, labels=labels,
                      T_star=None if T_star is None else {t: T_star[t] for t in s.frames},
                      cache_root=cache_root, device=None if serial else device,
                      progress=progress and serial and len(shards) == 1), handles[s.model]) for s in shards]
    seconds = {name: 0.0 for name in models}
    xi: dict[str, dict[int, np.ndarray]] = {name: {} for name in models}
    extras: dict[str, dict] = {name: {} for name in models}
    records, hits = [], 0
    for report in runner.map(run_shard, jobs, weights=[len(s.frames) for s in shards],
                             desc=f"attribution seq {sequence.seq} ({runner.workers} worker"
                                  f"{'s' if runner.workers > 1 else ''})", progress=progress):
        name = report.shard.model
        folder = workdir / name
        folder.mkdir(parents=True, exist_ok=True)
        for t, data in report.frames:  # each frame to disk as it comes; nothing kept in memory
            (folder / f"{t:06d}.npz").write_bytes(data)
        xi[name].update(report.xi)
        extras[name].update(report.extras)
        seconds[name] += report.seconds
        hits += len(report.cached)
        if cache is not None:  # workers count in their own cache objects
            cache.hits += len(report.cached)
            cache.misses += len(report.computed)
        records.append({"model": name, "frames": f"{report.shard.start}:{report.shard.stop}",
                        "computed": report.computed, "cached": report.cached, "seconds": round(report.seconds, 3),
                        "context_seconds": round(report.context_seconds, 3), "pid": report.pid,
                        "host": report.host, "started": round(report.started - t_wall, 3),
                        "finished": round(report.finished - t_wall, 3),
                        "received": round(time.time() - t_wall, 3)})
    results = {}
    for name, (model, ckpt) in models.items():
        proto = _record(model, ckpt, name, settings, method, sequence.seq, data_label)
        proto.frames = StoredFrames(workdir / name, list(frames))
        proto.frames.keepalive = owner  # the temporary folder lives as long as a result reads it
        proto.seconds = seconds[name]
        proto.context_seconds = plans[name].seconds
        proto.extras = extras[name]
        results[name] = proto
        message = (completeness_warning(name, [_scalars(f) for f in proto.frames], settings.warn_above,
                                        tolerance=settings.tolerance)
                   if proto.method == "ig" else None)
        if message:
            warnings.warn(message, stacklevel=2)
    records.sort(key=lambda r: (list(models).index(r["model"]), int(r["frames"].split(":")[0])))
    run = SaliencyRun(sequence=sequence, frames=frames, settings=settings, results=results,
                      checkpoints={n: c for n, (_, c) in models.items()}, data_label=data_label,
                      seconds=seconds, cache_hits=hits, xi=xi, shards=records,
                      contexts={n: p.record() for n, p in plans.items()},
                      runner={**runner.describe(), "shard_frames": shard_frames, "shards": len(shards)},
                      wall_seconds=time.perf_counter() - t_run)
    run.looks = probe_models(models, sequence, frames)  # a few forwards a frame: beside every map
    return run


def _scalars(fa):
    """A frame's numbers without its maps (a run's warnings must not hold every frame's maps)."""
    import dataclasses

    empty = np.zeros((0, 0, 0), np.float32)
    return dataclasses.replace(fa, prev=empty, cur=empty)


class _TemporaryFolder:
    """A folder removed when the last result reading from it is gone."""

    def __init__(self) -> None:
        self.path = Path(tempfile.mkdtemp(prefix="avo-xai-run-"))
        weakref.finalize(self, shutil.rmtree, str(self.path), True)


def _record(model, ckpt, name, settings, method, seq, data_label) -> AttributionResult:
    """An empty result of ``name`` as its engine would record it (method name, signedness)."""
    from avo_xai.attribution.methods import method_name, resolve_method

    m = resolve_method(method)
    return AttributionResult(model=name, arch=ckpt.arch, checkpoint_sha256=ckpt.sha256 or "", seq=seq,
                             target=settings.target_name or "custom", baseline=settings.baseline_name or "custom",
                             steps=settings.steps, input_size=tuple(ckpt.input_size), data=data_label,
                             method=method_name(m), signed=bool(getattr(m, "signed", True)))


def _alternative_map(run: SaliencyRun, which: str) -> str | None:
    """The map the report's toggle switches to: signed beside a magnitude map where the
    method's signs mean something, and the combined magnitude beside a signed map."""
    if which == "signed":
        return "combined"
    return "signed" if all(r.signed for r in run.results.values()) else None


def _animation_frames(frames: range) -> set[int]:
    if len(frames) <= ANIMATION_FRAMES:
        return set(frames)
    pick = np.linspace(0, len(frames) - 1, ANIMATION_FRAMES).round().astype(int)
    return {frames[k] for k in pick}


def _shrink(img: np.ndarray) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    if w <= ANIMATION_MAX_WIDTH:
        return img
    return cv2.resize(img, (ANIMATION_MAX_WIDTH, round(h * ANIMATION_MAX_WIDTH / w)), interpolation=cv2.INTER_AREA)


# -- the result folder ------------------------------------------------------------------------------
def report_figures(folder: ResultFolder) -> list[tuple[str, object]]:
    """Three panels of the range (first, middle, last) on one sheet."""
    panels = sorted((folder / "panels").glob("*.png"))
    pick = [panels[0], panels[len(panels) // 2], panels[-1]] if len(panels) >= 3 else panels
    if not pick:
        raise ResultError(f"{folder / 'panels'} holds no PNG panels, so {folder} is an incomplete result; {RERUN}")
    return [("saliency_panels", image_sheet([(f"frame {int(p.stem)}" if p.stem.isdigit() else p.stem, folder.image(p))
                                             for p in pick]))]


def report_sections(folder: ResultFolder, layout: Layout) -> list[Section]:
    """The report sections of a saliency result folder, from its files alone."""
    compact = layout.compact
    from avo_xai.report.frame_viewer import ANIMATION_BUDGET, per_frame_table, prediction_sections, viewer_section

    p = folder.parameters("seq", "frames", "target", "baseline", "steps", "clip_percentile", "clip_value")
    comp = folder.csv("completeness.csv")
    banners = folder.banners()
    anim = next(iter(sorted(folder.path.glob("saliency.*"))), None)
    figs = folder.figure_sections()
    anim_links = []
    if anim is not None and not compact:
        size = anim.stat().st_size
        if size <= ANIMATION_BUDGET:
            mime = "image/gif" if anim.suffix == ".gif" else "video/mp4"
            figs.append(Figure(f"data:{mime};base64," + base64.b64encode(anim.read_bytes()).decode("ascii"),
                               f"animation of frames {p['frames']}"))
        else:  # a long run's animation stays a file beside the report, which stays small
            href = anim.name if layout.report_dir is None else Path(os.path.relpath(anim.resolve(), layout.report_dir)).as_posix()
            anim_links.append((f"animation of frames {p['frames']} ({anim.name}, {size / 1e6:.0f} MB, in "
                               f"{'this folder' if layout.report_dir is None else folder})", quote(href)))
    methods = folder.manifest.get("methods") or ["ig"]
    ig = methods == ["ig"]
    agg = {"completeness": ["median", "max"]} if ig else {}
    if "covered_share" in comp.columns:
        agg["covered_share"] = ["median", "min"]
    summary = comp.groupby("model").agg(agg) if agg else comp.groupby("model").size().to_frame("frames")
    summary.columns = [" ".join(c) if isinstance(c, tuple) else c for c in summary.columns]
    summary = summary.reset_index()
    timings = pd.DataFrame(folder.manifest.get("timings", {})).T.reset_index(names="model")
    what = "Integrated gradients" if ig else f"{', '.join(methods)} (captum)"
    signed = p.get("map") == "signed"
    colour = ("Red is evidence for more of the target, blue for less: the attribution summed over colour "
              "channels and both frames with its sign," if signed else
              "Red intensity is |attribution| summed over colour channels and over both frames of the pair,")
    comp_notes = ([f"{int((comp['completeness'] > p.get('warn_above', 0.05)).sum())} frames above "
                   f"{p.get('warn_above', 0.05):.0%}"] if ig and (comp["completeness"] > p.get("warn_above", 0.05)).any()
                  else [])
    return [
        Section(f"Saliency: sequence {p['seq']}, frames {p['frames']}", text=[
            f"{what} of {p['target']} with the {p['baseline']} baseline, {_steps_text(p)}. {colour} upsampled "
            f"to the native frame size; one colour scale (the {p['clip_percentile']:g}th percentile, "
            f"{p['clip_value']:.3g}) is shared by every frame and model."], figures=figs, links=anim_links,
            banners=banners),
        *([] if compact else [viewer_section(folder, report_dir=layout.report_dir, viewer_id=layout.viewer_id)]),
        *looks_section(folder),
        *prediction_sections(folder, compact),
        *folder.moving(folder.manifest.get("moving_origin", "")),
        *linked_trust(folder),
        Section("Completeness and coverage", text=[
            "Completeness: |sum(attr) - (F(x) - F(baseline))| / |F(x) - F(baseline)| per frame (integration "
            "error; raise --steps or pass --tolerance). Covered share: (F(x) - F(baseline)) / F(x), the part of "
            "the output that the attribution explains at all; the rest is what the baseline pair already gives "
            "(through the recurrent state, for instance; the static baseline leaves only the motion)."],
            notes=comp_notes, tables=[table(summary, index=False)] + ([] if compact else
                                                                      [per_frame_table(comp, "completeness.csv")])),
        Section("Timings", tables=[table(timings, index=False)]),
        folder.provenance(),
    ]


def _steps_text(p: dict) -> str:
    """How IG was integrated: the steps, or what --tolerance asked for, called the estimate it is."""
    tol = p.get("tolerance")
    if tol is None:
        return f"{p['steps']} steps"
    nested = p.get("rule", "auto") in ("auto", "nested")
    safety = p.get("tolerance_safety", 1.0) or 1.0
    return (f"integrated by the {'nested midpoint rule' if nested else 'Gauss-Legendre rule, steps doubled,'} until "
            f"the estimated relative error of the maps{f' times {safety:g}' if safety != 1 else ''} was at most "
            f"{tol:g} (--tolerance; an estimate, not a bound) or --max-steps {p.get('max_steps')} was reached; each "
            "frame's points are in completeness.csv")


KIND = register_kind(ResultKind(
    name="saliency", sections=report_sections, figures=report_figures, figure_files=False,
    tables={"completeness.csv": (("model", "completeness"), ("completeness",))},
    title=lambda m: f"Saliency: sequence {m['parameters']['seq']}, frames {m['parameters']['frames']}"))


def write_saliency(run: SaliencyRun, out, source, animation: str = "gif", which: str = "combined",
                   segmentation=None, trust=None, captions=None) -> Path:
    """The saliency result folder: attributions (NPZ per frame), PNG panels at native resolution
    (and those of the other map, for the report's toggle), an animation, completeness and
    moving-object tables, manifest and report; with ``trust`` (a
    :class:`~avo_xai.analyses.trust.TrustResult`) its folder as ``trust/``, linked from the
    report. ``captions(model, frame) -> str``: a line on each model's tile (its estimate).
    Frames are drawn and written one at a time."""
    import pandas as pd

    from avo_xai._progress import tqdm
    from avo_xai.analyses.moving import moving_differences, moving_share, moving_summary
    from avo_xai.viz.overlay import write_animation, write_png

    table_ = prediction(run)
    if captions is None and table_ is not None:
        from avo_xai.evaluation.prediction import panel_caption

        rows = {(r["model"], int(r["frame"])): r for _, r in table_.iterrows()}
        captions = lambda name, t: panel_caption(rows[(name, t)]) if (name, t) in rows else ""  # noqa: E731
    maps = {which: "panels"}
    alt = _alternative_map(run, which)
    if alt is not None:
        maps[alt] = f"panels-{alt}"
    clips = {m: run.clip(m) for m in maps}
    params = {"seq": run.sequence.seq, "frames": f"{run.frames.start}:{run.frames.stop}",
              "camera": run.sequence.camera, "map": which, "clip_percentile": CLIP_PERCENTILE,
              "clip_value": clips[which], **run.settings.to_dict()}
    with ResultWriter(KIND, out, params, checkpoints=run.checkpoints, subtitle=f"{', '.join(run.models)} on {source.label}",
                      data={"source": source.label, "root": str(source.root),
                            "native_size": list(run.sequence.image_size)}) as w:
        for name, res in run.results.items():
            res.save(w.path(name))
        for folder in maps.values():
            w.path(folder).mkdir()
        animated, anim_panels = _animation_frames(run.frames), []
        for t in tqdm(run.frames, desc="panels", unit="frame", leave=False):
            lines = {n: captions(n, t) for n in run.models} if captions is not None else None
            for m, folder in maps.items():
                img = run.panel(t, clips[m], m, captions=lines)
                write_png(w.path(f"{folder}/{t:06d}.png"), img)
                if m == which and t in animated:
                    anim_panels.append(_shrink(img))
        write_animation(w.path(f"saliency.{animation}"), anim_panels, fps=5.0)
        del anim_panels
        w.json("frames.json", {"frames": list(run.frames), "models": run.models, "default_map": which,
                               "maps": {m: f"{folder}/{{frame:06d}}.png" for m, folder in maps.items()}})
        w.table("completeness.csv", pd.concat([r.completeness_table() for r in run.results.values()], ignore_index=True))
        moving_origin = ""
        if segmentation is not None:
            per_frame = pd.concat([moving_share(r, segmentation.moving) for r in run.results.values()],
                                  ignore_index=True)
            w.table("moving_share.csv", per_frame)
            w.table("moving_share_summary.csv", moving_summary(per_frame))
            w.table("moving_share_differences.csv", moving_differences(per_frame))
            moving_origin = segmentation.moving_origin
        timings = {n: {"seconds": round(s, 2), "seconds_per_frame": round(s / max(len(run.frames), 1), 3),
                       "context_seconds": round(run.results[n].context_seconds, 2)} for n, s in run.seconds.items()}
        w.extra(timings=timings, cache_hits=run.cache_hits, computed_frames=run.computed, moving_origin=moving_origin,
                models=run.models, methods=sorted({r.method for r in run.results.values()}), runner=run.runner,
                wall_seconds=round(run.wall_seconds, 2), context=run.contexts, shards=run.shards)
        extras = prediction_extras(run, w.folder, table_)
        if run.looks is not None:
            w.table("input_dependence.csv", run.looks)
            extras["banners"] = flag_sentences(run.looks) + extras["banners"]
        w.extra(**extras)
        if trust is not None:
            from avo_xai.analyses.trust import write_trust

            write_trust(trust, w.folder / "trust", source)
    return Path(out)


def prediction(run: SaliencyRun):
    """The models' estimates of every frame against the ground truth (NaN without it), one
    table for all models, from the estimates the shards returned."""
    import pandas as pd

    from avo_xai.evaluation.prediction import prediction_table

    parts = [prediction_table(run.xi[name], run.sequence, run.frames, name) for name in run.models
             if run.xi.get(name)]
    return pd.concat(parts, ignore_index=True) if parts else None


def prediction_extras(run: SaliencyRun, folder: Path, table) -> dict:
    """What the prediction beside the explanation adds to a result: ``prediction.csv`` (the
    models' estimates against the ground truth) and banners for models used on data unlike
    their training data."""
    from avo_xai.evaluation.prediction import out_of_distribution

    if table is None:
        return {"banners": []}
    table.to_csv(folder / "prediction.csv", index=False)
    banners = [b for name in run.models
               if (b := out_of_distribution(run.checkpoints[name], run.data_label, table, name=name))]
    return {"banners": banners}
