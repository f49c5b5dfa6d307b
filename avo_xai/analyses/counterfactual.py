"""Counterfactuals: what each model estimates when the pair shows the world without some objects,
or with the moving ones frozen, and how far that moves the estimate and its error.

A saliency map says where the gradient is; an intervention says what the estimate depends on.
For every frame t of the range the pair (t-1, t) is edited by an
:class:`~avo_xai.analyses.interventions.Intervention` and both pairs are run:

- ``context="original"``: the recurrent state before the step is the original sequence's (the
  state the engine's maps hold), so the difference is the effect of the pair alone;
- ``context="edited"``: every frame from the sequence start is edited and the context re-run,
  the model's life in the edited world (state and pair both change).

The effect of frame t is the change of the estimated motion, ``delta_trans_m`` (norm of the
change of the translation) and ``delta_rot_deg`` (angle of the rotation between the two
estimates), and the change of its error against the ground truth (edited minus original: a
negative change means the removed objects made the estimate worse). With ``maps`` the edited
pair is attributed as well, and the attribution mass on the removed objects' pixels is followed:
how much of it reappears elsewhere.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from avo_xai._progress import tqdm
from avo_xai.analyses.interventions import EditedFrame, Intervention
from avo_xai.analyses.object_effects import (
    EACH_OBJECT_EDIT,
    ObjectRun,
    object_figures,
    object_panel,
    object_sections,
    object_viewer_rows,
    per_frame_effects,
    write_object_tables,
)
from avo_xai.data.frames import resize_rgb
from avo_xai.errors import AvoXaiError, DataError
from avo_xai.geometry import se3_exp
from avo_xai.report.folder import Layout, ResultFolder
from avo_xai.report.html import Figure, Section, table
from avo_xai.report.writer import ResultWriter
from avo_xai.results import ResultKind, register_kind
from avo_xai.analyses.effects import (  # noqa: F401 (EFFECT_COLUMNS, STATISTICS: the kind's columns, users')
    EFFECT_COLUMNS,
    NO_PIXEL_FLAG,
    STATISTIC_WORDS,
    STATISTICS,
    effect_differences,
    effect_rows,
    effect_summary,
    measured,
)

CONTEXTS = ("original", "edited")
CLIP_PERCENTILE = 99.0



def slug(name: str) -> str:
    """A folder name for an edit (``remove-class:car,truck`` -> ``remove-class-car-truck``)."""
    return name.replace(":", "-").replace(",", "-").replace(" ", "_")


@dataclass
class CounterfactualRun:
    """Each model's estimates on the original and on the edited pairs of ``frames``."""

    sequence: Any
    frames: range
    interventions: list[Intervention]
    context: str
    effects: pd.DataFrame
    checkpoints: dict[str, Any]
    data_label: str = ""
    moving_origin: str = ""
    original_maps: dict[str, Any] = field(default_factory=dict)  # model -> AttributionResult
    edited_maps: dict[tuple[str, str], Any] = field(default_factory=dict)  # (edit, model) -> AttributionResult
    moved: pd.DataFrame | None = None
    #: (edit, model, run) -> the drive over the range, (len(frames) + 1, 4, 4) poses relative to
    #: frame ``frames.start - 1``, by the model's own composition (context "edited" only)
    drives: dict[tuple[str, str, str], np.ndarray] = field(default_factory=dict)
    settings: Any = None
    seconds: dict[str, float] = field(default_factory=dict)
    seed: int = 0

    @property
    def models(self) -> list[str]:
        return list(self.checkpoints)

    @property
    def edits(self) -> list[str]:
        return [iv.name for iv in self.interventions]

    def intervention(self, edit: str) -> Intervention:
        return next(iv for iv in self.interventions if iv.name == edit)

    def summary(self) -> pd.DataFrame:
        return effect_summary(self.effects, seed=self.seed)

    def differences(self) -> pd.DataFrame:
        return effect_differences(self.effects, seed=self.seed)

    def trajectory_errors(self) -> pd.DataFrame:
        return trajectory_errors(self.effects, self.sequence, self.drives)


# -- estimates ----------------------------------------------------------------------------------------
def _frames_chw(frames: tuple[EditedFrame, EditedFrame], size: tuple[int, int]) -> np.ndarray:
    return np.stack([resize_rgb(f.rgb, size).transpose(2, 0, 1) for f in frames])


def _step_xi(model, images, state, reference):
    """xi of one step on the pair ``images`` (2, 3, H, W) uint8, the state held."""
    import torch

    x = model.preprocess(torch.from_numpy(images).float().div_(255.0).to(_device(model)))
    native, _ = model.step(torch.cat([x[:1], x[1:]], 1), state)
    return model.to_xi(native, reference)[0].double().cpu().numpy()


def _device(model):
    from avo_xai.models.protocol import device_of

    return device_of(model)


#: what yaw_bias_deg is, in the report; yaw is positive for a right turn (evaluation/prediction.py)
YAW_BIAS_WORDS = ("yaw_bias_deg the mean yaw error a frame, estimate minus truth (positive: it turns right more, or "
                  "left less, than the truth; negative: left more, or right less)")

#: the columns of trajectory_errors.csv
TRAJECTORY_COLUMNS = ("edit", "model", "run", "frames", "path_length_m", "t_rel_percent", "r_rel_deg_per_100m",
                      "ate_rmse_m", "yaw_bias_deg")


def trajectory_errors(effects: pd.DataFrame, sequence,
                      drives: dict[tuple[str, str, str], np.ndarray] | None = None) -> pd.DataFrame:
    """With ``context="edited"`` (the model's life in the edited world), each model's trajectory
    over the range from the original and from the edited frames, against the ground truth: the
    KITTI segment errors (NaN on a path shorter than the first segment length), ATE and the mean
    yaw error a frame (the heading bias; positive: the model turns right more, or left less, than
    the truth). ``drives``: (edit, model, run) -> poses relative to the frame before the range
    (:attr:`CounterfactualRun.drives`, the model's own composition, as ``evaluate`` composes
    them); a drive not in it is the integral of exp(xi) of the effects. Empty for the original
    context, where the edited steps do not make a drive, or without ground truth."""
    from avo_xai.evaluation.metrics import evaluate_odometry
    from avo_xai.geometry import integrate_increments, se3_log

    rows = []
    edited = effects[effects["context"] == "edited"] if len(effects) else effects
    if not len(edited) or not sequence.has_ground_truth:
        return pd.DataFrame(columns=TRAJECTORY_COLUMNS)
    poses, rel = np.asarray(sequence.poses, np.float64), sequence.relative_poses()
    for (edit, model), g in edited.groupby(["edit", "model"], sort=False):
        g = g.sort_values("frame")
        frames = g["frame"].to_numpy()
        if len(frames) < 2 or np.any(np.diff(frames) != 1):
            continue  # a drive needs consecutive frames
        gt = poses[frames[0] - 1:frames[-1] + 1]
        gt_yaw = np.degrees(se3_log(rel[frames - 1])[:, 4])
        for run, tag in (("original", "orig"), ("edited", "edited")):
            xi = g[[f"{tag}_xi_{i}" for i in range(6)]].to_numpy(np.float64, copy=True)
            own = (drives or {}).get((edit, model, run))
            est = (gt[0] @ own if own is not None and len(own) == len(gt)
                   else np.asarray(integrate_increments(se3_exp(xi), gt[0])))
            m = evaluate_odometry(gt, est)
            rows.append({"edit": edit, "model": model, "run": run, "frames": f"{frames[0]}:{frames[-1] + 1}",
                         "path_length_m": m.path_length_m,
                         "t_rel_percent": np.nan if m.t_rel_percent is None else m.t_rel_percent,
                         "r_rel_deg_per_100m": np.nan if m.r_rel_deg_per_100m is None else m.r_rel_deg_per_100m,
                         "ate_rmse_m": m.ate_rmse_m,
                         "yaw_bias_deg": float(np.mean(np.degrees(xi[:, 4]) - gt_yaw))})
    return pd.DataFrame(rows, columns=TRAJECTORY_COLUMNS)


def _area(frame: EditedFrame) -> float:
    return float(frame.changed.mean())


class _Unchanged:
    """Whether edited frames are the original frames, pixel for pixel (each original frame read
    once, only for frames whose pair the edit marks)."""

    def __init__(self, sequence) -> None:
        self.sequence, self._same = sequence, {}

    def __call__(self, frame: int, edited: EditedFrame) -> bool:
        if frame not in self._same:
            original = self.sequence.load_rgb(frame)
            self._same[frame] = edited.rgb.shape == original.shape and np.array_equal(edited.rgb, original)
        return self._same[frame]

    def pair(self, t: int, prev: EditedFrame, cur: EditedFrame) -> bool:
        """The pair ending at ``t`` is marked by its edit (some pixel in ``changed``) and yet both
        of its frames are the originals."""
        return bool((prev.changed.any() or cur.changed.any()) and self(t - 1, prev) and self(t, cur))


def _edited_inputs(intervention: Intervention, sequence, frames: range, sizes, context: str, moving,
                   progress: bool):
    """Per input size: the edited pairs (frame -> (2, 3, H, W) uint8) for ``context="original"``,
    the edited stack of frames 0 through the range for ``"edited"``; and per frame of the range
    the share of the pair the edit changed, the moving-object share of the original pair and
    whether the edit marked pixels of the pair but changed none (:data:`NO_PIXEL_FLAG`)."""
    from avo_xai.inference.frames import FrameStack

    native = tuple(sequence.image_size)
    unchanged = _Unchanged(sequence)
    moving_area = np.array([np.nan if moving is None else
                            0.5 * float(np.mean(moving(t - 1, native)) + np.mean(moving(t, native))) for t in frames])
    if context == "original":
        pairs: dict = {size: {} for size in sizes}
        edited_area, no_pixel = [], []
        for t in tqdm(frames, desc=f"{intervention.name} pairs", unit="pair", disable=not progress, leave=False):
            pair = intervention.pair(t)
            edited_area.append(0.5 * (_area(pair[0]) + _area(pair[1])))
            no_pixel.append(unchanged.pair(t, *pair))
            for size in sizes:
                pairs[size][t] = _frames_chw(pair, size)
        return pairs, moving_area, np.asarray(edited_area), np.asarray(no_pixel, bool)
    data = {size: np.empty((frames.stop, 3, *size), np.uint8) for size in sizes}
    changed, kept = {}, {}
    for f in tqdm(range(frames.stop), desc=f"{intervention.name} frames", unit="frame", disable=not progress,
                  leave=False):
        fr = intervention.frame(f)
        if f >= frames.start - 1:
            changed[f], kept[f] = _area(fr), fr
        for size in sizes:
            data[size][f] = resize_rgb(fr.rgb, size).transpose(2, 0, 1)
    stacks = {size: FrameStack(sequence=sequence, frames=range(frames.stop), size=size, data=data[size])
              for size in sizes}
    no_pixel = np.array([unchanged.pair(t, kept[t - 1], kept[t]) for t in frames], bool)
    return stacks, moving_area, np.array([0.5 * (changed[t - 1] + changed[t]) for t in frames]), no_pixel


def _check_changes(intervention: Intervention, frames: range, edited_area: np.ndarray, no_pixel: np.ndarray) -> None:
    """An edit that marks pixels of every pair of the range and changes none is refused (its
    zero effect would read as a measurement); some such pairs are a warning, and the summary
    leaves them out."""
    if not no_pixel.any():
        return
    why = ("inpainting fills the marked pixels from the unmarked ones around them, and masks that cover the whole "
           "frame leave none; check the masks (--seg-masks or --segmenter)" if not intervention.exact else
           "the edit left the frames as they were; check the edit")
    if no_pixel.all():
        raise DataError(f"--edit {intervention.name} marks {100 * float(np.mean(edited_area)):.0f} % of the pixels "
                        f"of every pair of frames {frames.start}:{frames.stop} but changes none of them: {why}")
    flagged = [t for t, f in zip(frames, no_pixel) if f]
    shown = ", ".join(map(str, flagged[:10])) + (", ..." if len(flagged) > 10 else "")
    warnings.warn(f"--edit {intervention.name} marks pixels of the pairs ending at frames {shown} ({len(flagged)} of "
                  f"{len(frames)}) but changes none of them; effects.csv flags them ({NO_PIXEL_FLAG}) and the "
                  f"summary leaves them out: {why}", stacklevel=3)


def run_counterfactual(models: dict[str, tuple[Any, Any]], sequence, frames: range,
                       interventions: Intervention | list[Intervention], context: str = "original", moving=None,
                       settings=None, maps: bool = False, cache=None, data_label: str = "", progress: bool = True,
                       moving_origin: str = "", seed: int = 0) -> CounterfactualRun:
    """Run every model (name -> (model, checkpoint or card)) on the original and on each
    intervention's edited pairs of ``frames``. ``moving(frame, size) -> bool mask``: the moving
    objects of the original frames (for ``moving_area``; None: unknown). ``maps``: attribute the
    pairs too, by ``settings`` (an :class:`~avo_xai.attribution.engine.AttributionSettings`)."""
    import torch

    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context

    interventions = list(interventions) if isinstance(interventions, (list, tuple)) else [interventions]
    if not interventions:
        raise AvoXaiError("no edit given; give at least one --edit")
    names = [iv.name for iv in interventions]
    if len(set(names)) != len(names):
        raise AvoXaiError(f"--edit names {', '.join(sorted({n for n in names if names.count(n) > 1}))} twice; give "
                          "each edit once")
    if context not in CONTEXTS:
        raise AvoXaiError(f"context {context!r}: give original (the pair edited, the state of the original "
                          "sequence) or edited (every frame from the sequence start edited)")
    for iv in interventions:
        if context == "edited" and not iv.edits_context:
            raise AvoXaiError(f"--edit {iv.name} is defined for a pair (the objects of frame t stay where they were "
                              "in frame t-1), not for a whole sequence; use --context original")
    if frames.start < 1:
        raise AvoXaiError("frame 0 has no previous frame; start the range at 1")
    chosen = list(frames)
    sizes = list(dict.fromkeys(tuple(ckpt.input_size) for _, ckpt in models.values()))
    originals = {size: FrameStack.load(sequence, range(frames.stop), size, progress) for size in sizes}
    edited, areas = {}, {}
    for iv in interventions:
        edited[iv.name], *areas[iv.name] = _edited_inputs(iv, sequence, frames, sizes, context, moving, progress)
        _check_changes(iv, frames, areas[iv.name][1], areas[iv.name][2])
    T_star = None
    if maps and settings is not None and settings.target_name == "loss" and sequence.has_ground_truth:
        rel = sequence.relative_poses()
        T_star = {t: torch.as_tensor(rel[t - 1], dtype=torch.float32)[None] for t in chosen}
    rows, original_maps, edited_maps, seconds, drives = [], {}, {}, {}, {}
    for name, (model, ckpt) in models.items():
        t0 = time.perf_counter()
        size = tuple(ckpt.input_size)
        stack = originals[size]
        model.eval()
        stateful = model.context.kind != "none"
        ctx = run_context(model, stack)
        engine = _engine(name, model, ckpt, settings, context) if maps else None
        if maps:
            original_maps[name] = engine.explain(stack, frames, context=ctx, T_star=T_star, cache=cache,
                                                 progress=False, data_label=data_label)
        for iv in interventions:
            inputs = edited[iv.name][size]
            ctx_edit = run_context(model, inputs) if context == "edited" else ctx
            # an input the edit left as it was gives the original estimate itself: the same function of the
            # same bytes (recomputed, float rounding could differ in the last bit with the memory layout)
            same = _unchanged(stack, inputs, chosen, context)
            xi_o, xi_e = [], []
            with torch.no_grad():
                for t in chosen:
                    if context == "edited":
                        xi_o.append(ctx.xi_at(t).double().cpu().numpy().reshape(6))
                        xi_e.append(xi_o[-1] if same[t] else ctx_edit.xi_at(t).double().cpu().numpy().reshape(6))
                        continue
                    state = ctx.state_before(t) if stateful else None
                    reference = ctx.reference_before(t)
                    k = t - stack.frames.start
                    xi_o.append(_step_xi(model, stack.data[k - 1:k + 1], state, reference))
                    xi_e.append(xi_o[-1] if same[t] else _step_xi(model, inputs[t], state, reference))
            xi_o, xi_e = np.stack(xi_o), np.stack(xi_e)
            if not (np.isfinite(xi_o).all() and np.isfinite(xi_e).all()):
                raise AvoXaiError(f"{name}: an estimate on the original or the {iv.name} pairs is NaN or infinite; "
                                  "check the checkpoint and the frames")
            rows.append(effect_rows(name, chosen, xi_o, xi_e, sequence, *areas[iv.name][:2], iv.name, context,
                                    no_pixel=areas[iv.name][2]))
            if context == "edited":
                drives[(iv.name, name, "original")] = _drive(model, ctx, frames)
                drives[(iv.name, name, "edited")] = _drive(model, ctx_edit, frames)
            if maps:
                edited_maps[(iv.name, name)] = _attribute_edited(engine, model, stack, inputs, ctx, ctx_edit, frames,
                                                                 T_star, cache, context, data_label, progress)
        seconds[name] = time.perf_counter() - t0
    run = CounterfactualRun(sequence=sequence, frames=frames, interventions=interventions, context=context,
                            effects=pd.concat(rows, ignore_index=True),
                            checkpoints={n: c for n, (_, c) in models.items()}, data_label=data_label,
                            moving_origin=moving_origin, original_maps=original_maps, edited_maps=edited_maps,
                            settings=settings, seconds=seconds, seed=seed, drives=drives)
    if maps:
        run.moved = moved_attribution(run)
    return run


def _drive(model, ctx, frames: range) -> np.ndarray:
    """The drive over ``frames`` of a context run from the sequence start: the model's own pose
    composition of every step (as ``evaluate`` composes them), seen from frame ``frames.start - 1``
    ((len(frames) + 1, 4, 4) poses, the first the identity)."""
    from avo_xai.inference.predict import model_trajectory

    poses = model_trajectory(model, ctx.xi.detach().double().cpu().numpy(),
                             ctx.native.detach().double().cpu().numpy(), np.eye(4))
    poses = poses[frames.start - 1 - ctx.first_frame:frames.stop - ctx.first_frame]
    return np.linalg.inv(poses[0]) @ poses


def _unchanged(stack, inputs, frames: list[int], context: str) -> dict[int, bool]:
    """Per frame: whether the model's input is the original's, byte for byte (the pair; with the
    edited context every frame from the sequence start)."""
    if context == "original":
        return {t: np.array_equal(stack.data[t - 1:t + 1], inputs[t]) for t in frames}
    equal = np.cumprod([np.array_equal(a, b) for a, b in zip(stack.data, inputs.data)]).astype(bool)
    return {t: bool(equal[t]) for t in frames}


def _engine(name, model, ckpt, settings, context):
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer

    engine = SequenceExplainer(model, ckpt, settings or AttributionSettings(), name=name)
    if engine.pair_baseline is not None and context == "original":
        raise AvoXaiError(f"--baseline {engine.settings.baseline_name} takes its images from the sequence, which an "
                          "edited pair is not part of; give a per-image baseline (black, blur, ...) with --maps")
    return engine


def _attribute_edited(engine, model, stack, inputs, ctx, ctx_edit, frames, T_star, cache, context, data_label,
                      progress):
    """The edited pairs' attributions: of the edited world's run (cached by its frames), or of each
    edited pair with the original state (computed)."""
    import torch

    from avo_xai.models.protocol import state_to

    if context == "edited":
        return engine.explain(inputs, frames, context=ctx_edit, T_star=T_star, cache=cache, progress=False,
                              data_label=data_label)
    result = engine.empty_result(stack, data_label, ctx.seconds)
    stateful = model.context.kind != "none"
    for t in tqdm(frames, desc=f"IG {engine.name} edited pairs", unit="frame", disable=not progress, leave=False):
        images = torch.from_numpy(inputs[t]).float().div_(255.0).to(engine.device)
        state = ctx.state_before(t) if stateful else None
        reference = ctx.reference_before(t)
        t_star = None if T_star is None else T_star[t].to(engine.device)
        result.frames.append(engine.attribute_frame(
            images[:1], images[1:], None if state is None else state_to(state, engine.device), t, t_star,
            reference=None if reference is None else reference.to(engine.device)))
    return result


def _resized_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = size
    return cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0


def moved_attribution(run: CounterfactualRun) -> pd.DataFrame:
    """Per model, edit and frame: the share of |attribution| on the pixels the edit changed, in
    the original and in the edited pair's map, and ``moved_elsewhere``: of the original share on
    those pixels, the part the edited map puts on the other pixels instead, ``1 - edited share /
    original share`` (1: all of it moves, 0: what is now seen there keeps it, negative: it draws
    more; NaN where the original map puts nothing there). Shares, not masses: the two maps
    explain different outputs, so their totals differ."""
    rows = []
    for (edit_name, name), edit in run.edited_maps.items():
        orig = run.original_maps[name]
        size = tuple(orig.input_size)
        for fo, fe in zip(orig.frames, edit.frames):
            prev, cur = run.intervention(edit_name).pair(fo.frame)
            masks = [_resized_mask(prev.changed, size), _resized_mask(cur.changed, size)]
            o = [np.abs(fo.prev).sum(0), np.abs(fo.cur).sum(0)]
            e = [np.abs(fe.prev).sum(0), np.abs(fe.cur).sum(0)]
            on_o = sum(float(a[m].sum()) for a, m in zip(o, masks))
            on_e = sum(float(a[m].sum()) for a, m in zip(e, masks))
            tot_o, tot_e = sum(float(a.sum()) for a in o), sum(float(a.sum()) for a in e)
            rows.append({"model": name, "frame": fo.frame, "edit": edit_name, "orig_share_on_edited": on_o / tot_o if tot_o else np.nan,
                         "edited_share_on_edited": on_e / tot_e if tot_e else np.nan,
                         "orig_mass": tot_o, "edited_mass": tot_e,
                         "moved_elsewhere": 1.0 - (on_e / tot_e) / (on_o / tot_o) if on_o > 0 and tot_e > 0
                         else np.nan})
    return pd.DataFrame(rows)


# -- the result folder ----------------------------------------------------------------------------------
def report_figures(folder: ResultFolder) -> list[tuple[str, object]]:
    from avo_xai.viz.counterfactual_plot import effect_timeline


    effects = folder.csv("effects.csv")
    p = folder.parameters("seq", "edit")
    if p["edit"] == EACH_OBJECT_EDIT:  # many rows a frame: the scores' figures tell the story
        return object_figures(folder)
    return [("effect_timeline", effect_timeline(effects, title=f"sequence {p['seq']}: {p['edit']}"))]



def _summary_table(summary: pd.DataFrame) -> pd.DataFrame:
    shown = summary.copy()
    shown.insert(2, "meaning", shown["statistic"].map(STATISTIC_WORDS).fillna(""))
    return shown.drop(columns=["block"], errors="ignore")


def _interventions(folder: ResultFolder) -> list[dict]:
    ivs = folder.manifest.get("interventions", [])
    return [iv for iv in ivs if isinstance(iv, dict)] if isinstance(ivs, list) else []


def report_sections(folder: ResultFolder, layout: Layout) -> list[Section]:
    from avo_xai.report.frame_viewer import per_frame_table, viewer_section

    p = folder.parameters("seq", "frames", "edit", "context")
    effects = folder.csv("effects.csv")
    summary = folder.csv("effect_summary.csv")
    ivs = _interventions(folder)
    notes = []
    if NO_PIXEL_FLAG in effects.columns:
        for edit, g in effects.groupby("edit", sort=False):
            left_out = sorted(set(g["frame"]) - set(measured(g)["frame"]))
            if left_out:
                shown = ", ".join(map(str, left_out[:20])) + (", ..." if len(left_out) > 20 else "")
                notes.append(f"{edit}: the pairs ending at frames {shown} ({len(left_out)}) are marked by the "
                             "edit but not changed by it (no pixel differs); the summary leaves them out")
    for iv in ivs:
        if not iv.get("exact", True):
            area = effects.loc[effects["edit"] == iv.get("name"), "edited_area"].mean()
            notes.append(f"{iv.get('name')}: approximate: inpainted ({iv.get('method', '')}); the fill covers "
                         f"{100 * area:.1f} % of the pixels of the pairs on average, so part of the effect may be "
                         "the fill's")
    how = "; ".join(f"{iv.get('name')}: {iv.get('method', '')}" for iv in ivs)
    context = ("the recurrent state before each step is the original sequence's (the effect of the pair alone)"
               if p["context"] == "original" else
               "every frame from the sequence start is edited and the context re-run (the model's life in the edited "
               "world)")
    timeline = folder / "effect_timeline.png"
    sections = [Section(f"Counterfactual: {p['edit']} on sequence {p['seq']}, frames {p['frames']}",
                        banners=folder.banners(), notes=notes, text=[
        (f"Each pair of the range is run as it is and edited ({how}); {context}. The effect is the change of the "
        "estimate (delta_trans_m: norm of the change of the translation; delta_rot_deg: angle between the two "
        "rotations) and of its error against the ground truth (edited minus original: negative means the objects "
        "made the estimate worse)."),
        *folder.interval_text("effect_differences.csv")],
        tables=[table(_summary_table(summary), "per edit and model, over the frames (intervals: circular block "
                                               "bootstrap)", index=False)],
        figures=[Figure(folder.png_uri(timeline), "the effect of each frame beside the moving-object area")]
        if timeline.is_file() else [])]

    sections += object_sections(folder, exact=all(iv.get("exact", True) for iv in ivs))
    drives = folder.csv("trajectory_errors.csv", required=False)
    if drives is not None and len(drives):
        sections.append(Section("The drive with and without the edit", text=[
            ("Each model's trajectory over the range (composed as evaluate composes it: by the model's own "
             "composition where it has one), from the original frames and from the edited world, against "
             "the ground truth: t_rel and r_rel are the KITTI segment errors (100-800 m; n/a on a shorter path), "
             f"{YAW_BIAS_WORDS}. The error "
             "that the edited run no longer makes is what the removed objects cost the model.")],
            tables=[table(drives, "per edit, model and run", index=False)]))
    moved = folder.csv("moved_attribution.csv", required=False)
    if moved is not None and len(moved):
        means = moved.groupby(["edit", "model"], sort=False)[["orig_share_on_edited", "edited_share_on_edited",
                                                              "moved_elsewhere"]].mean().reset_index()
        sections.append(Section("Where the attribution goes", text=[
            ("The share of |attribution| on the pixels the edit changed, in the original pair's map and in the edited "
             "pair's, and moved_elsewhere: of the original share on those pixels, the part the edited pair's map puts "
             "on the other pixels instead (1: all of it moves, 0: what is now seen there keeps it, negative: it "
             "draws more; means over frames).")],
            tables=[table(means, "per edit and model", index=False)]))
    viewer = (folder / "frames.json").is_file() and not layout.compact
    if viewer:
        sections.append(viewer_section(folder, report_dir=layout.report_dir, viewer_id=layout.viewer_id,
                                       rows=object_viewer_rows(folder) if "object_id" in effects else
                                       _viewer_rows(effects)))
    if not layout.compact:
        shown = effects[["model", "frame", "edit", "moving_area", "edited_area", "delta_trans_m", "delta_rot_deg",
                         "orig_trans_m", "edited_trans_m", "trans_error_change_m", "rot_error_change_deg"]]
        sections.append(Section("Per frame", tables=[per_frame_table(shown, "effects.csv", viewer=viewer)]))
    sections.append(folder.provenance())
    return sections


def _viewer_rows(effects: pd.DataFrame) -> tuple[list[str], dict[str, list[list[str]]]]:
    columns = ["model", "edit", "delta_trans_m", "delta_rot_deg", "orig_trans_m", "edited_trans_m",
               "trans_error_change_m"]
    rows: dict[str, list[list[str]]] = {}
    for _, r in effects.sort_values("frame", kind="stable").iterrows():
        rows.setdefault(str(int(r["frame"])), []).append(
            [str(r["model"]), str(r["edit"]), *[f"{float(r[c]):.4g}" if pd.notna(r[c]) else "n/a" for c in columns[2:]]])
    return columns, rows


KIND = register_kind(ResultKind(
    name="counterfactual", sections=report_sections, figures=report_figures,
    tables={"effects.csv": (("model", "frame", "edit", *EFFECT_COLUMNS), ("frame", *EFFECT_COLUMNS)),
            "effect_summary.csv": (("edit", "model", "statistic", "estimate", "ci_low", "ci_high"),
                                   ("estimate", "ci_low", "ci_high"))},
    title=lambda m: f"Counterfactual: {m['parameters']['edit']}, sequence {m['parameters']['seq']}"))


def _panel(run: CounterfactualRun, t: int, clip: float | None) -> np.ndarray:
    """Frame t and, for each edit, its edited form with the changed pixels marked; with maps each
    model's map of the original and of each edited pair, on one colour scale."""
    from avo_xai.viz.overlay import red_overlay, side_by_side, stack_rows

    import cv2

    original = run.sequence.load_rgb(t)
    edited = {iv.name: iv.pair(t)[1] for iv in run.interventions}
    changed = np.zeros(original.shape[:2], np.uint8)
    for fr in edited.values():
        changed |= fr.changed.astype(np.uint8)
    outlined = original.copy()
    contours, _ = cv2.findContours(changed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(outlined, contours, -1, (255, 0, 255), 1, cv2.LINE_AA)
    tiles = [(f"frame {t} (magenta: what the edits change)", outlined),
             *[(f"frame {t}, {name}", fr.rgb) for name, fr in edited.items()]]
    rows = [side_by_side(tiles)]
    e = run.effects
    for name, orig in run.original_maps.items():
        maps = [(f"{name} on the original", red_overlay(original, orig.frame(t).saliency("combined"), clip))]
        for iv in run.interventions:
            r = e[(e["model"] == name) & (e["frame"] == t) & (e["edit"] == iv.name)].iloc[0]
            fe = run.edited_maps[(iv.name, name)].frame(t)
            maps.append((f"{name}, {iv.name}: {r['orig_trans_m']:.2f} -> {r['edited_trans_m']:.2f} m",
                         red_overlay(edited[iv.name].rgb, fe.saliency("combined"), clip)))
        rows.append(side_by_side(maps))
    return stack_rows(rows)


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    from avo_xai.data.synthetic.writer import PNG

    if not cv2.imwrite(str(path), img, PNG):
        raise AvoXaiError(f"could not write {path}; check the folder is writable")


def _write_frame(w: ResultWriter, iv: Intervention, t: int) -> None:
    """Edited frame t of ``iv``, KITTI-named, with its masks."""
    import cv2

    folder = f"frames/{slug(iv.name)}"
    fr = iv.frame(t) if iv.edits_context else iv.pair(t)[1]
    _write_png(w.path(f"{folder}/{t:06d}.png"), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR))
    _write_png(w.path(f"{folder}/changed/{t:06d}.png"), fr.changed.astype(np.uint8) * 255)
    if fr.semantic is not None:
        _write_png(w.path(f"{folder}/semantic/{t:06d}.png"), fr.semantic)
    if fr.dynamic is not None:
        _write_png(w.path(f"{folder}/dynamic/{t:06d}.png"), fr.dynamic)


def _written(run: CounterfactualRun, iv: Intervention) -> list[int]:
    """The edited frames the pairs use: t-1 and t of every pair, or t alone for a pair edit."""
    return sorted(set(run.frames) | ({t - 1 for t in run.frames} if iv.edits_context else set()))


def write_counterfactual(run: CounterfactualRun, out, source) -> Path:
    """The counterfactual result folder: effects.csv, effect_summary.csv, effect_differences.csv,
    each edit's frames as frames/EDIT/NNNNNN.png (KITTI naming, the originals' size) with their
    masks (changed/: the pixels of the removed or moved objects; semantic/ and dynamic/ for a
    re-rendered world), a panel a frame for the report's viewer, with maps both pairs'
    attributions and moved_attribution.csv, the manifest and report.html."""
    from avo_xai.viz.overlay import shared_clip, write_png

    params = {"seq": run.sequence.seq, "frames": f"{run.frames.start}:{run.frames.stop}",
              "edit": ", ".join(run.edits), "edits": run.edits, "context": run.context,
              "camera": run.sequence.camera, "seed": run.seed, "maps": bool(run.original_maps),
              **(run.settings.to_dict() if run.settings is not None and run.original_maps else {})}
    with ResultWriter(KIND, out, params, checkpoints=run.checkpoints,
                      subtitle=f"{', '.join(run.models)} on {run.data_label or source.label}",
                      data={"source": source.label, "root": str(source.root),
                            "native_size": list(run.sequence.image_size)}) as w:
        w.table("effects.csv", run.effects)
        w.table("effect_summary.csv", run.summary())
        diffs = run.differences()
        if len(diffs):
            w.table("effect_differences.csv", diffs)
        drives = run.trajectory_errors()
        if len(drives):
            w.table("trajectory_errors.csv", drives)
        records = []
        for iv in run.interventions:
            written = _written(run, iv)
            records.append({"name": iv.name, "method": iv.method, "exact": bool(iv.exact),
                            "frames": f"frames/{slug(iv.name)}", "written_frames": f"{written[0]}:{written[-1] + 1}"})
        clip = None
        if run.original_maps:
            for name, res in run.original_maps.items():
                res.save(w.path(f"attributions/{name}/original"))
            for (edit, name), res in run.edited_maps.items():
                res.save(w.path(f"attributions/{name}/{slug(edit)}"))
            clip = shared_clip([np.abs(r.saliency_stack("combined")) for r in
                                [*run.original_maps.values(), *run.edited_maps.values()]], CLIP_PERCENTILE)
            w.table("moved_attribution.csv", run.moved)
        w.path("panels").mkdir()
        written = {iv.name: set(_written(run, iv)) for iv in run.interventions}
        for t in tqdm(sorted(set().union(*written.values())), desc="edited frames and panels", unit="frame",
                      leave=False):
            for iv in run.interventions:  # frame by frame, so that each rendered frame is used while kept
                if t in written[iv.name]:
                    _write_frame(w, iv, t)
            if t in run.frames:
                write_png(w.path(f"panels/{t:06d}.png"), _panel(run, t, clip))
        w.json("frames.json", {"frames": list(run.frames), "models": run.models, "default_map": "pair",
                               "maps": {"pair": "panels/{frame:06d}.png"}})
        w.extra(models=run.models, interventions=records, moving_origin=run.moving_origin,
                timings={n: round(v, 2) for n, v in run.seconds.items()})
    return Path(out)


__all__ = ["CONTEXTS", "NO_PIXEL_FLAG", "STATISTICS", "YAW_BIAS_WORDS", "CounterfactualRun", "effect_differences",
           "effect_rows", "effect_summary", "measured", "moved_attribution", "run_counterfactual", "slug",
           "trajectory_errors", "write_counterfactual"]


def write_object_counterfactual(run: ObjectRun, out, source, sequence, frames: range, checkpoints: dict,
                                settings=None, seed: int = 0, data_label: str = "") -> Path:
    """The counterfactual result folder of ``remove-each-object``: effects.csv (one row per model,
    frame and object), effect_summary.csv over frames, the scores and tables of
    :func:`write_object_tables`, a panel a frame for the viewer, the manifest and report.html."""
    from avo_xai.viz.overlay import write_png

    per_frame = per_frame_effects(run.effects)
    params = {"seq": sequence.seq, "frames": f"{frames.start}:{frames.stop}", "edit": EACH_OBJECT_EDIT,
              "edits": [EACH_OBJECT_EDIT], "context": "original", "camera": sequence.camera, "seed": seed,
              "maps": bool(len(run.objects)), "methods": sorted(set(run.objects.method)) if len(run.objects) else [],
              "max_objects": run.max_objects, **(settings.to_dict() if settings is not None else {})}
    with ResultWriter(KIND, out, params, checkpoints=checkpoints,
                      subtitle=f"{', '.join(checkpoints)} on {data_label or source.label}",
                      data={"source": source.label, "root": str(source.root),
                            "native_size": list(sequence.image_size)}) as w:
        w.table("effects.csv", run.effects)
        w.table("effect_summary.csv", effect_summary(per_frame, seed=seed) if len(per_frame) else
                pd.DataFrame(columns=["edit", "model", "statistic", "estimate", "ci_low", "ci_high"]))
        diffs = effect_differences(per_frame, seed=seed) if len(per_frame) else pd.DataFrame()
        if len(diffs):
            w.table("effect_differences.csv", diffs)
        write_object_tables(w, run)
        first = {}
        for (model, method), result in run.maps.items():
            first.setdefault(model, (method, result))
        for t in tqdm(frames, desc="panels", unit="frame", leave=False):
            shown = {(m, meth): res.frame(t) for m, (meth, res) in first.items()}
            write_png(w.path(f"panels/{t:06d}.png"), object_panel(sequence, t, run.visible.get(t, []), shown))
        w.json("frames.json", {"frames": list(frames), "models": list(checkpoints), "default_map": "pair",
                               "maps": {"pair": "panels/{frame:06d}.png"}})
        w.extra(models=list(checkpoints), interventions=[{"name": EACH_OBJECT_EDIT, "method": run.method,
                                                          "exact": bool(run.exact)}],
                frames_without_objects=run.frames_without_objects,
                timings={n: round(v, 2) for n, v in run.seconds.items()})
    return Path(out)
