"""Each object alone: the causal effect of every object of a pair, and each method's mass on it.

For every frame t of a range, the objects visible in frame t-1 or t are removed one at a time
and the pair is run again with the recurrent state of the original sequence (the effect of the
pair alone). The effect of an object is the change of the explained target (``--target``, the
quantity the maps attribute) when it is removed, with its sign. The maps of the original pair
are computed once per model and method, and every object's mass is read off them.

The objects come from :mod:`avo_xai.data.objects` (re-rendered on the built-in world, inpainted
on real frames).

At the class level each class's mass is set beside the effect of removing the whole class.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import pandas as pd

from avo_xai._progress import tqdm
from avo_xai.data.frames import resize_rgb
from avo_xai.data.objects import InpaintedObjects, RenderedObjects, VisibleObject
from avo_xai.analyses.effects import EFFECT_COLUMNS, NO_PIXEL_FLAG, effect_rows
from avo_xai.errors import AvoXaiError
from avo_xai.stats.agreement import OBJECT_COLUMNS, agreement_scores, class_timeline, object_masses

#: the edit of every row of a per-object run, as effects.csv names it
EACH_OBJECT_EDIT = "remove-each-object"
__all__ = ["EACH_OBJECT_EDIT", "InpaintedObjects", "ObjectRun", "RenderedObjects", "VisibleObject",
           "object_figures", "object_sections", "object_viewer_rows", "run_object_effects",
           "object_panel", "per_frame_effects", "write_object_tables"]


# -- the run ------------------------------------------------------------------------------------------
@dataclass
class ObjectRun:
    """Effects of every object (``effects``: one row per model, frame and object), and with
    methods, each method's mass on every object and class and the scores."""

    effects: pd.DataFrame
    objects: pd.DataFrame  # objects.csv
    classes: pd.DataFrame  # per model, method, frame and class: mass and the class removal's effect
    agreement: pd.DataFrame
    differences: pd.DataFrame
    timeline: pd.DataFrame
    method: str  # how the objects were removed, in words
    exact: bool
    frames_without_objects: list[int] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    max_objects: int | None = None
    visible: dict[int, list[VisibleObject]] = field(default_factory=dict)  # frame -> its objects, largest first
    maps: dict[tuple[str, str], Any] = field(default_factory=dict)  # (model, method) -> AttributionResult


def _cover(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The share of each map pixel (the model's input size) that a frame-sized mask covers."""
    h, w = size
    return cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)


def _pair_tensor(prev: np.ndarray, cur: np.ndarray, size, device):
    import torch

    x = np.stack([resize_rgb(prev, size).transpose(2, 0, 1), resize_rgb(cur, size).transpose(2, 0, 1)])
    t = torch.from_numpy(x).float().div_(255.0).to(device)
    return t[:1], t[1:]


def _xi(model, prev, cur, state, reference) -> np.ndarray:
    """xi of one step on the pair (images (1, 3, H, W) in [0, 1]), the state held."""
    import torch

    native, _ = model.step(torch.cat([model.preprocess(prev), model.preprocess(cur)], 1), state)
    return model.to_xi(native, reference)[0].double().cpu().numpy()


def _motion_rows(name: str, xi_pairs: list, sequence) -> pd.DataFrame:
    """The counterfactual's per-pair columns (estimates, errors, changes) of every object's removal."""
    if not xi_pairs:
        return pd.DataFrame()
    frames = [t for t, *_ in xi_pairs]
    xi_o, xi_e = np.stack([p[1] for p in xi_pairs]), np.stack([p[2] for p in xi_pairs])
    area = np.array([p[3] for p in xi_pairs])
    return effect_rows(name, frames, xi_o, xi_e, sequence, np.full(len(frames), np.nan), area, EACH_OBJECT_EDIT,
                       "original")


def run_object_effects(models: dict[str, tuple[Any, Any]], source, frames: range, settings=None,
                       methods: list[str] | tuple[str, ...] = (), max_objects: int | None = None,
                       cache=None, classes: bool = True, data_label: str = "", progress: bool = True,
                       seed: int = 0) -> ObjectRun:
    """Remove every object of every pair of ``frames`` alone (``source``: :class:`RenderedObjects`
    or :class:`InpaintedObjects`), measure the target's change per model (name -> (model,
    checkpoint)), and with ``methods`` score each method's mass against those effects."""
    import time

    import torch

    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context
    from avo_xai.models.protocol import state_to

    settings = settings or AttributionSettings()
    if frames.start < 1:
        raise AvoXaiError("frame 0 has no previous frame; start the range at 1")
    if max_objects is not None and max_objects < 1:
        raise AvoXaiError(f"--max-objects {max_objects}: give at least 1")
    chosen = list(frames)
    visible = {}
    for t in tqdm(chosen, desc="objects", unit="pair", disable=not progress, leave=False):
        visible[t] = source.objects(t)[:max_objects]
    empty = [t for t in chosen if not visible[t]]
    edited = {}
    for t in tqdm(chosen, desc="objects removed", unit="pair", disable=not progress, leave=False):
        for obj in visible[t]:
            edited[(t, obj.object_id)] = source.without(obj)
    present = {}
    if classes:
        for t in tqdm(chosen, desc="classes removed", unit="pair", disable=not progress, leave=False):
            names = sorted({o.object_class for o in visible[t]})
            present[t] = {n: source.without_class(t, n) for n in names}
    effect_rows, object_rows, class_rows, motion_rows, seconds, maps = [], [], [], [], {}, {}
    sizes = {tuple(ckpt.input_size) for _, ckpt in models.values()}
    stacks = {size: FrameStack.load(source.sequence, range(frames.stop), size, progress) for size in sizes}
    for name, (model, ckpt) in models.items():
        t0 = time.perf_counter()
        size = tuple(ckpt.input_size)
        stack = stacks[size]
        model.eval()
        ctx = run_context(model, stack)
        stateful = model.context.kind != "none"
        judge = SequenceExplainer(model, ckpt, settings, name=name)  # the target, as every method explains it
        device = judge.device
        T_star = None
        if settings.target_name == "loss":
            if not source.sequence.has_ground_truth:
                raise AvoXaiError("--target loss needs the poses of the sequence; give poses/NN.txt or another target")
            rel = source.sequence.relative_poses()
            T_star = {t: torch.as_tensor(rel[t - 1], dtype=torch.float32)[None].to(device) for t in chosen}
        xi_pairs = []
        with torch.no_grad():
            for t in chosen:
                t_star = None if T_star is None else T_star[t]
                state = ctx.state_before(t) if stateful else None
                state = None if state is None else state_to(state, device)
                reference = ctx.reference_before(t)
                reference = None if reference is None else reference.to(device)
                # the original pair goes the same way as the edited ones (same buffers, same kernels), so
                # that an object the model does not read has an effect of exactly zero
                prev, cur = _pair_tensor(source.sequence.load_rgb(t - 1), source.sequence.load_rgb(t), size, device)
                f_orig = float(judge.explained_function(prev, cur, state, t_star, reference))
                xi_orig = _xi(model, prev, cur, state, reference)
                for obj in visible[t]:
                    prev, cur = _pair_tensor(*edited[(t, obj.object_id)], size, device)
                    f_edit = float(judge.explained_function(prev, cur, state, t_star, reference))
                    xi_pairs.append((t, xi_orig, _xi(model, prev, cur, state, reference), obj.area))
                    x0, x1, y0, y1 = obj.bounds()
                    effect_rows.append({"model": name, "frame": t, "object_id": obj.object_id,
                                        "object_class": obj.object_class, "object_area": obj.area,
                                        "x_min": x0, "x_max": x1, "y_min": y0, "y_max": y1,
                                        "target": settings.target_name, "orig_target": f_orig,
                                        "edited_target": f_edit, "effect": f_edit - f_orig})
                for cls, pair in present.get(t, {}).items():
                    prev, cur = _pair_tensor(*pair, size, device)
                    f_edit = float(judge.explained_function(prev, cur, state, t_star, reference))
                    class_rows.append({"model": name, "frame": t, "object_class": cls, "effect": f_edit - f_orig})
        motion_rows.append(_motion_rows(name, xi_pairs, source.sequence))
        for method in methods:
            engine = SequenceExplainer(model, ckpt, settings, name=name, method=method)
            result = engine.explain(stack, frames, context=ctx, T_star=None if T_star is None else
                                    {t: v.cpu() for t, v in T_star.items()}, cache=cache, progress=progress,
                                    data_label=data_label)
            maps[(name, method)] = result
            for fa in result.frames:
                for obj in visible[fa.frame]:
                    mass_abs, mass_signed = object_masses(fa.prev, fa.cur, _cover(obj.prev, size), _cover(obj.cur, size))
                    object_rows.append({"model": name, "method": method, "frame": fa.frame, "object_id": obj.object_id,
                                        "mass_abs": mass_abs, "mass_signed": mass_signed})
                if classes:
                    for cls in present.get(fa.frame, {}):
                        m_abs, m_signed = object_masses(fa.prev, fa.cur, _cover(source.class_mask(fa.frame - 1, cls), size),
                                                        _cover(source.class_mask(fa.frame, cls), size))
                        class_rows.append({"model": name, "method": method, "frame": fa.frame, "object_class": cls,
                                           "mass_abs": m_abs, "mass_signed": m_signed})
        seconds[name] = time.perf_counter() - t0
    effects = pd.DataFrame(effect_rows, columns=["model", "frame", "object_id", "object_class", "object_area", "x_min",
                                                 "x_max", "y_min", "y_max", "target", "orig_target", "edited_target",
                                                 "effect"])
    if len(effects):  # the estimate's change in words, as effects.csv of every edit has it
        motion = pd.concat(motion_rows, ignore_index=True).drop(columns=["model", "frame"])
        effects = pd.concat([effects.reset_index(drop=True), motion.reset_index(drop=True)], axis=1)
    objects = _objects_table(effects, pd.DataFrame(object_rows, columns=["model", "method", "frame", "object_id",
                                                                        "mass_abs", "mass_signed"]))
    cls_table = _classes_table(pd.DataFrame(class_rows))
    if len(objects):
        agreement, differences = agreement_scores(objects, seed=seed)
    else:
        from avo_xai.stats.agreement import AGREEMENT_COLUMNS, DIFFERENCE_COLUMNS

        agreement, differences = pd.DataFrame(columns=AGREEMENT_COLUMNS), pd.DataFrame(columns=DIFFERENCE_COLUMNS)
    timeline = class_timeline(cls_table) if len(cls_table) and "method" in cls_table else pd.DataFrame()
    return ObjectRun(effects=effects, objects=objects, classes=cls_table, agreement=agreement, differences=differences,
                     timeline=timeline, method=source.method, exact=source.exact, frames_without_objects=empty,
                     seconds=seconds, max_objects=max_objects, visible=visible, maps=maps)


def _objects_table(effects: pd.DataFrame, masses: pd.DataFrame) -> pd.DataFrame:
    if not len(masses):
        return pd.DataFrame(columns=OBJECT_COLUMNS)
    merged = masses.merge(effects.rename(columns={"object_area": "area"}), on=["model", "frame", "object_id"])
    return merged[list(OBJECT_COLUMNS)]


def _classes_table(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per model, method, frame and class: the mass and the class removal's effect."""
    columns = ["model", "method", "frame", "object_class", "mass_abs", "mass_signed", "effect"]
    if not len(rows) or "method" not in rows:
        return pd.DataFrame(columns=columns)
    effects = rows[rows.method.isna()][["model", "frame", "object_class", "effect"]]
    masses = rows[rows.method.notna()].drop(columns=["effect"])
    return masses.merge(effects, on=["model", "frame", "object_class"])[columns]


# -- the result folder --------------------------------------------------------------------------------
def write_object_tables(w, run: ObjectRun) -> None:
    """objects.csv, agreement.csv, agreement_differences.csv, classes.csv and class_timeline.csv
    into a counterfactual result folder (``w``: its :class:`~avo_xai.report.writer.ResultWriter`)."""
    if len(run.objects):
        w.table("objects.csv", run.objects)
        w.table("agreement.csv", run.agreement)
        if len(run.differences):
            w.table("agreement_differences.csv", run.differences)
    if len(run.classes):
        w.table("classes.csv", run.classes)
    if len(run.timeline):
        w.table("class_timeline.csv", run.timeline)


def object_figures(folder) -> list[tuple[str, object]]:
    from avo_xai.viz.agreement_plot import agreement_forest, class_timeline_plot, mass_effect_scatter

    agreement = folder.csv("agreement.csv", required=False)
    if agreement is None or not len(agreement):
        return []
    diffs = folder.csv("agreement_differences.csv", required=False)
    out = [("agreement_forest", agreement_forest(agreement, diffs if diffs is not None else pd.DataFrame(
               columns=["model", "method_a", "method_b", "difference", "low", "high"]))),
           ("mass_effect_scatter", mass_effect_scatter(folder.csv("objects.csv")))]
    timeline = folder.csv("class_timeline.csv", required=False)
    if timeline is not None and len(timeline):
        out.append(("class_timeline", class_timeline_plot(timeline)))
    return out


def object_sections(folder, exact: bool) -> list:
    """The report's sections on each object alone: the methods ranked per model with their
    intervals, mass against effect, and the salient class beside the causal one."""
    from avo_xai.stats.agreement import ranking
    from avo_xai.report.html import Figure, Section, table

    agreement = folder.csv("agreement.csv", required=False)
    if agreement is None or not len(agreement):
        return []
    notes = [] if exact else ["approximate: inpainted (the objects are connected components of the vehicle and "
                              "person classes of the masks, filled from the pixels around them)"]
    flagged = agreement[agreement.flagged.astype(str).str.lower() == "true"]
    notes += [f"{r.model}, {r.method}: the interval of spearman holds 0, so its maps do not rank the objects by "
              "what they do" for r in flagged.itertuples()]
    text = [("Each object of each pair (every class but buildings) is removed alone and the pair run again with the "
             "recurrent state of the original sequence; its effect is the change of the explained target. A method "
             "agrees with the interventions when its mass on an object (the map summed over the object's pixels in "
             "both frames) predicts that effect: spearman ranks |mass| against |effect| over all objects (95 % "
             "block-bootstrap interval over frames), top_share is the share of frames whose top-mass object is the "
             "top-effect one (chance_share: picking one at random), sign_agreement the share of objects whose "
             "signed mass predicts the effect's sign (a positive mass, taken away, lowers the target).")]
    figures = [Figure(folder.png_uri(folder / f"{name}.png"), caption) for name, caption in (
        ("agreement_forest", "spearman per model and method, best first, and the paired differences"),
        ("mass_effect_scatter", "each object's |mass| against the |effect| of removing it"),
        ("class_timeline", "per frame: the class with the most mass (salient) and the one whose removal moves "
                           "the target most (causal)")) if (folder / f"{name}.png").is_file()]
    tables = [table(ranking(agreement), "methods per model, best agreement first", index=False)]
    diffs = folder.csv("agreement_differences.csv", required=False)
    if diffs is not None and len(diffs):
        tables.append(table(diffs, "paired differences of spearman between methods (same frame resamples)",
                            index=False))
    timeline = folder.csv("class_timeline.csv", required=False)
    if timeline is not None and len(timeline):
        agree = timeline.groupby(["model", "method"], sort=False)["agree"].mean().reset_index(name="share_agree")
        tables.append(table(agree, "share of frames whose salient class is the causal one", index=False))
    return [Section("Do the maps point at what the estimate depends on?", notes=notes, text=text, tables=tables,
                    figures=figures)]


def per_frame_effects(effects: pd.DataFrame) -> pd.DataFrame:
    """One row per model and frame, the mean over the frame's objects: what removing one object
    of the pair does on average (the counterfactual summary's rows are frames)."""
    if not len(effects):
        return effects
    numeric = [c for c in EFFECT_COLUMNS if c in effects]
    out = effects.groupby(["model", "frame"], sort=False)[numeric].mean().reset_index()
    out.insert(2, "edit", EACH_OBJECT_EDIT)
    out.insert(3, "context", "original")
    out[NO_PIXEL_FLAG] = False
    return out


def object_panel(sequence, t: int, objects: list[VisibleObject], maps: dict) -> np.ndarray:
    """Frame t with each object boxed and numbered, and each model's map of the first method."""
    from avo_xai.viz.overlay import red_overlay, side_by_side

    frame = sequence.load_rgb(t).copy()
    for obj in objects:
        x0, x1, y0, y1 = obj.bounds()
        cv2.rectangle(frame, (x0, y0), (x1, y1), (255, 0, 255), 1)
        cv2.putText(frame, str(obj.object_id), (x0, max(8, y0 - 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 0), 1,
                    cv2.LINE_AA)
    tiles = [(f"frame {t}: the objects removed one at a time", frame)]
    for (model, method), fa in maps.items():
        saliency = cv2.resize(np.abs(fa.cur).sum(0).astype(np.float32), (frame.shape[1], frame.shape[0]),
                              interpolation=cv2.INTER_NEAREST)
        clip = float(np.percentile(saliency, 99.0)) or 1.0
        tiles.append((f"{model}, {method} (frame t)", red_overlay(sequence.load_rgb(t), saliency, clip)))
    return side_by_side(tiles)


def object_viewer_rows(folder) -> tuple[list[str], dict[str, list[list[str]]]]:
    """The frame viewer's rows: each object of the chosen frame, its effect and each method's mass."""
    effects = folder.csv("effects.csv")
    objects = folder.csv("objects.csv", required=False)
    methods = sorted(set(objects.method)) if objects is not None and len(objects) else []
    masses = ({} if not methods else
              objects.pivot_table(index=["model", "frame", "object_id"], columns="method", values="mass_abs").to_dict("index"))
    columns = ["model", "object_id", "object_class", "object_area", "effect", *[f"|mass| {m}" for m in methods]]
    rows: dict[str, list[list[str]]] = {}
    for r in effects.sort_values(["frame", "model", "object_area"], ascending=[True, True, False]).itertuples():
        m = masses.get((r.model, r.frame, r.object_id), {})
        rows.setdefault(str(int(r.frame)), []).append(
            [str(r.model), str(int(r.object_id)), str(r.object_class), f"{r.object_area:.4f}", f"{r.effect:+.4g}",
             *[f"{m[k]:.4g}" if k in m and m[k] == m[k] else "n/a" for k in methods]])
    return columns, rows
