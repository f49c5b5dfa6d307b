"""The paper's scenarios: frames of the six kinds of its attribution figure (saturation, turning,
straight driving and three with moving objects), found from the ground-truth motion, the
exposure and the moving-object masks, attributed by each model and drawn as one sheet.

How each kind is found (candidates are the frames asked for; chosen frames are at least
``min_gap`` apart, picked in the order saturation, turning, moving objects, straight, the rarest
first so that the common kinds do not take their frames):

- ``saturation``: the largest share of near-saturated pixels (gray >= :data:`SATURATION_LEVEL`)
  in frame t. Long sequences are sampled every ``stride`` frames, then the best samples'
  neighbours are read too. Missing when no frame reaches :data:`MIN_SATURATED_SHARE`.
- ``turning``: the largest |yaw rate| of the ground truth (degrees a frame about the camera's
  vertical axis, see :mod:`avo_xai.evaluation.prediction`). Missing without ground truth or
  when no frame turns by :data:`MIN_TURN_DEG`.
- ``straight``: among frames at least :data:`STRAIGHT_SPEED_SHARE` of the sequence's fast speed
  (90th percentile), the smallest largest |yaw rate| over +-:data:`STRAIGHT_WINDOW` frames.
- ``moving_1..3``: the largest moving-object area shares of frame t (ground-truth motion masks of
  the built-in data, or the vehicle and person classes of user masks), at least
  ``max(min_gap, len(frames) // 8)`` apart so that they tend to show different objects; frames
  where moving objects cover more than :data:`MAX_MOVING_AREA` are left out (no background is
  left to prefer over them), and with ground truth so are frames where the ego car is slower
  than :data:`MOVING_SPEED_SHARE` of the fast speed (a stopped car's map explains almost no
  motion). Missing without masks.

A kind that cannot be found is returned with ``frame=None`` and the reason; nothing is faked.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from avo_xai._progress import tqdm
from avo_xai.evaluation.prediction import out_of_distribution, panel_caption, prediction_table, yaw_deg
from avo_xai.errors import AvoXaiError
from avo_xai.report.folder import Layout, ResultFolder
from avo_xai.report.html import Figure, Section, table
from avo_xai.report.writer import ResultWriter
from avo_xai.results import ResultKind, register_kind
from avo_xai.viz.plots import image_sheet

SCENARIOS = ("saturation", "turning", "straight", "moving_1", "moving_2", "moving_3")
TITLES = {"saturation": "Saturation", "turning": "Turning", "straight": "Straight movement",
          "moving_1": "Moving object 1", "moving_2": "Moving object 2", "moving_3": "Moving object 3"}
_ORDER = ("saturation", "turning", "moving_1", "moving_2", "moving_3", "straight")

SATURATION_LEVEL = 250  # gray value from which a pixel counts as near-saturated
MIN_SATURATED_SHARE = 0.02
MIN_TURN_DEG = 0.5  # deg a frame
STRAIGHT_WINDOW = 5  # frames either side
STRAIGHT_SPEED_SHARE = 0.75
MIN_MOVING_AREA = 0.005
MAX_MOVING_AREA = 0.6
MOVING_SPEED_SHARE = 0.25  # of the fast speed: moving-object frames are taken while the ego car drives
MAX_READS = 400  # frames read per scan before sampling with a stride
CLIP_PERCENTILE = 99.0

MaskFn = Callable[[int, tuple[int, int]], np.ndarray]


@dataclass(frozen=True)
class Scenario:
    """One panel of the figure: its kind, the frame (None: not found), the score that chose it
    (saturated share, yaw rate in deg/frame, largest |yaw rate| over the window, or moving area
    share) and the reason in words."""

    kind: str
    frame: int | None
    score: float
    reason: str

    @property
    def found(self) -> bool:
        return self.frame is not None

    @property
    def title(self) -> str:
        return TITLES.get(self.kind, self.kind)


def _free(t: int, taken: list[int], gap: int) -> bool:
    return all(abs(t - c) >= gap for c in taken)


def _span(cands: list[int]) -> str:
    return f"frames {cands[0]}:{cands[-1] + 1}"


def _scan(cands: list[int], score: Callable[[int], float], stride: int, top: int = 4,
          desc: str = "", progress: bool = False) -> dict[int, float]:
    """Scores of every ``stride``-th candidate, then of the neighbours of the ``top`` best."""
    sampled = cands[::stride]
    scores = {t: score(t) for t in tqdm(sampled, desc=desc, unit="frame", disable=not progress, leave=False)}
    if stride > 1:
        index = {t: k for k, t in enumerate(cands)}
        for t in sorted(scores, key=lambda f: -scores[f])[:top]:
            k = index[t]
            for j in range(max(0, k - stride + 1), min(len(cands), k + stride)):
                if cands[j] not in scores:
                    scores[cands[j]] = score(cands[j])
    return scores


def _resolve_moving(sequence, moving) -> MaskFn | None:
    if isinstance(moving, str):
        if moving != "auto":
            raise ValueError(f"moving must be 'auto', None, a mask function or a SegmentationSource, not {moving!r}")
        if "dynamic" not in sequence.aux_folders():
            return None
        from avo_xai.analyses.segmentation import SegmentationSource

        return SegmentationSource.for_sequence(sequence).moving
    if moving is None:
        return None
    return moving.moving if hasattr(moving, "moving") else moving


def find_scenarios(sequence, frames: Iterable[int] | None = None, moving: Any = "auto", min_gap: int = 20,
                   stride: int | None = None, saturation_level: int = SATURATION_LEVEL,
                   progress: bool = False) -> list[Scenario]:
    """The six scenarios of :data:`SCENARIOS` among ``frames`` (default: every frame with a
    predecessor) of ``sequence``, in that order.

    ``moving``: ``"auto"`` (the sequence's own ground-truth moving-object masks where it has
    them), None (no masks), a ``(frame, size) -> bool mask`` function or a
    :class:`~avo_xai.analyses.segmentation.SegmentationSource`. ``stride``: read every
    ``stride``-th frame for exposure and masks (default: at most :data:`MAX_READS` reads)."""
    cands = sorted({int(t) for t in (frames if frames is not None else range(1, sequence.n_frames)) if int(t) >= 1})
    if not cands:
        raise AvoXaiError(f"no frames to look for scenarios in sequence {sequence.seq}; give a range after frame 0")
    if min_gap < 1:
        raise AvoXaiError(f"min_gap {min_gap}: frames must be at least 1 apart")
    stride = stride or max(1, math.ceil(len(cands) / MAX_READS))
    span = _span(cands)
    sampled = f", read every {stride} frames and around the best" if stride > 1 else ""
    taken: list[int] = []
    found: dict[str, Scenario] = {}

    def pick(scores: dict[int, float], gap: int, order_key=None) -> int | None:
        """The best free frame: the highest score (or the smallest ``order_key``), the earliest on ties."""
        order = sorted(scores, key=order_key or (lambda t: (-scores[t], t)))
        return next((t for t in order if _free(t, taken, gap)), None)

    # saturation -------------------------------------------------------------------------------
    def saturated(t: int) -> float:
        gray = cv2.cvtColor(sequence.load_rgb(t), cv2.COLOR_RGB2GRAY)
        return float((gray >= saturation_level).mean())

    sat = _scan(cands, saturated, stride, desc="exposure", progress=progress)
    best = pick(sat, min_gap)
    if best is not None and sat[best] >= MIN_SATURATED_SHARE:
        taken.append(best)
        found["saturation"] = Scenario("saturation", best, sat[best],
                                       f"{100 * sat[best]:.1f}% of the pixels near saturation (gray >= "
                                       f"{saturation_level}), the most of {span}{sampled}")
    else:
        most = max(sat, key=sat.get)
        found["saturation"] = Scenario("saturation", None, float("nan"),
                                       f"no frame with {100 * MIN_SATURATED_SHARE:.0f}% of its pixels near saturation "
                                       f"(gray >= {saturation_level}) in {span}; the most is "
                                       f"{100 * sat[most]:.1f}% at frame {most}{sampled}")

    # motion from the ground truth ---------------------------------------------------------------
    speed = yaw = None
    if sequence.has_ground_truth:
        rel = sequence.relative_poses()
        idx = np.asarray(cands) - 1
        speed = dict(zip(cands, np.linalg.norm(rel[idx, :3, 3], axis=1).tolist()))
        yaw = dict(zip(cands, yaw_deg(rel[idx]).tolist()))
    if yaw is None:
        note = f"{sequence.ground_truth_note}: the motion is unknown"
        found["turning"] = Scenario("turning", None, float("nan"), note)
    else:
        t = pick({k: abs(v) for k, v in yaw.items()}, min_gap)
        if t is not None and abs(yaw[t]) >= MIN_TURN_DEG:
            taken.append(t)
            side = "right" if yaw[t] > 0 else "left"
            found["turning"] = Scenario("turning", t, yaw[t], f"yaw rate {yaw[t]:+.2f} deg/frame ({side} turn), the "
                                        f"largest |yaw rate| of {span}")
        else:
            top = max(abs(v) for v in yaw.values())
            found["turning"] = Scenario("turning", None, float("nan"), f"no turn of {MIN_TURN_DEG} deg/frame in "
                                        f"{span} (largest |yaw rate| {top:.2f} deg/frame)")

    # moving objects -------------------------------------------------------------------------------
    mask_fn = _resolve_moving(sequence, moving)
    kinds = ("moving_1", "moving_2", "moving_3")
    if mask_fn is None:
        for k in kinds:
            found[k] = Scenario(k, None, float("nan"), "no moving-object masks for this data (the built-in data has "
                                "them; on KITTI give --seg-masks DIR, whose vehicle and person classes stand in)")
    else:
        h, w = sequence.image_size
        size = (max(1, h // 4), max(1, w // 4))
        area = _scan(cands, lambda t: float(np.mean(mask_fn(t, size))), stride, top=12, desc="moving objects",
                     progress=progress)
        usable = {t: a for t, a in area.items() if MIN_MOVING_AREA <= a <= MAX_MOVING_AREA}
        driving = ""
        if speed is not None:  # the ego car moving: a stopped car's map explains (almost) no motion
            fast = float(np.percentile(list(speed.values()), 90))
            usable = {t: a for t, a in usable.items() if speed[t] >= MOVING_SPEED_SHARE * fast}
            driving = f" while driving (at least {MOVING_SPEED_SHARE:.0%} of the fast speed, {fast:.2f} m/frame)"
        gap = max(min_gap, len(cands) // 8)
        for n, k in enumerate(kinds, start=1):
            t = pick(usable, gap)
            if t is None:
                found[k] = Scenario(k, None, float("nan"),
                                    f"{'no' if n == 1 else 'no further'} frame of {span} with moving objects covering "
                                    f"{100 * MIN_MOVING_AREA:.1f}-{100 * MAX_MOVING_AREA:.0f}% of it{driving}"
                                    f"{'' if n == 1 else f' at least {gap} frames from the others'}")
                continue
            taken.append(t)
            found[k] = Scenario(k, t, usable[t], f"moving objects cover {100 * usable[t]:.1f}% of the frame, the "
                                f"largest share of {span}{driving} at least {gap} frames from the other picks "
                                f"(frames above {100 * MAX_MOVING_AREA:.0f}% left out){sampled}")

    # straight -----------------------------------------------------------------------------------
    if speed is None:
        found["straight"] = Scenario("straight", None, float("nan"), f"{sequence.ground_truth_note}: the motion is "
                                     "unknown")
    else:
        fast = float(np.percentile(list(speed.values()), 90))
        steady = {}
        for t in cands:
            if speed[t] >= STRAIGHT_SPEED_SHARE * fast and fast > 0:
                around = [abs(yaw[k]) for k in range(t - STRAIGHT_WINDOW, t + STRAIGHT_WINDOW + 1) if k in yaw]
                steady[t] = max(around)
        t = pick(steady, min_gap, order_key=lambda f: (steady[f], -speed[f], f))
        if t is None:
            found["straight"] = Scenario("straight", None, float("nan"), f"no free frame of {span} at "
                                         f"{STRAIGHT_SPEED_SHARE:.0%} of the fast speed ({fast:.2f} m/frame)")
        else:
            taken.append(t)
            found["straight"] = Scenario("straight", t, steady[t], f"speed {speed[t]:.2f} m/frame, |yaw rate| at most "
                                         f"{steady[t]:.2f} deg/frame over frames {t - STRAIGHT_WINDOW}.."
                                         f"{t + STRAIGHT_WINDOW}: the straightest fast stretch of {span}")
    return [found[k] for k in SCENARIOS]


# -- attribution ----------------------------------------------------------------------------------------
@dataclass
class ScenarioRun:
    """The scenarios of one sequence, each model's attribution of their frames, and the per-frame
    prediction table (frames 1 through the last scenario frame)."""

    sequence: Any
    frames: range  # where the scenarios were looked for
    scenarios: list[Scenario]
    settings: Any
    results: dict[str, Any]  # model -> AttributionResult of the scenario frames
    predictions: pd.DataFrame
    checkpoints: dict[str, Any]
    data_label: str = ""
    banners: dict[str, str] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    cache_hits: int = 0
    min_gap: int = 20

    @property
    def models(self) -> list[str]:
        return list(self.results)

    def clip(self, which: str = "combined", percentile: float = CLIP_PERCENTILE) -> float:
        """One colour scale over every scenario frame of every model."""
        from avo_xai.viz.overlay import shared_clip

        return shared_clip([np.abs(r.saliency_stack(which)) for r in self.results.values()], percentile)

    def overlay(self, model: str, frame: int, clip: float, which: str = "combined") -> np.ndarray:
        from avo_xai.viz.overlay import red_overlay, signed_overlay

        draw = signed_overlay if which == "signed" else red_overlay
        return draw(self.sequence.load_rgb(frame), self.results[model].frame(frame).saliency(which), clip)

    def prediction(self, model: str, frame: int) -> pd.Series:
        p = self.predictions
        return p[(p["model"] == model) & (p["frame"] == frame)].iloc[0]

    def table(self) -> pd.DataFrame:
        """One row per scenario: kind, frame, score, reason and each model's speed and yaw-rate
        estimate and errors at that frame (empty where the kind was not found)."""
        rows = []
        for s in self.scenarios:
            row: dict[str, Any] = {"kind": s.kind, "frame": s.frame, "score": s.score, "reason": s.reason}
            for m in self.models:
                p = self.prediction(m, s.frame) if s.found else None
                for col in ("est_speed_m", "gt_speed_m", "speed_error_m", "est_yaw_rate_deg", "gt_yaw_rate_deg",
                            "yaw_error_deg", "trans_error_m", "rot_error_deg"):
                    row[f"{m}_{col}"] = float(p[col]) if p is not None else np.nan
            rows.append(row)
        out = pd.DataFrame(rows)
        out["frame"] = out["frame"].astype("Int64")
        return out


def run_scenarios(models: dict[str, tuple[Any, Any]], sequence, scenarios: list[Scenario], settings=None,
                  cache=None, data_label: str = "", progress: bool = True, frames: range | None = None,
                  min_gap: int = 20) -> ScenarioRun:
    """Attribute the frame of every found scenario for every model (name -> (model, checkpoint
    or card)), with the recurrent context from frame 0 computed once per model."""
    import torch

    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer, completeness_warning
    from avo_xai.attribution.result import AttributionResult
    from avo_xai.inference.frames import FrameStack

    settings = settings or AttributionSettings()
    chosen = sorted({s.frame for s in scenarios if s.found})
    if not chosen:
        raise AvoXaiError(f"no scenario was found in sequence {sequence.seq}: "
                          + "; ".join(f"{s.kind}: {s.reason}" for s in scenarios))
    last = chosen[-1]
    T_star = None
    if settings.target_name == "loss" and sequence.has_ground_truth:
        rel = sequence.relative_poses()
        T_star = {t: torch.as_tensor(rel[t - 1], dtype=torch.float32)[None] for t in chosen}
    stacks: dict[tuple[int, int], Any] = {}
    results, seconds, tables, banners = {}, {}, [], {}
    hits0 = cache.hits if cache is not None else 0
    for name, (model, ckpt) in models.items():
        t0 = time.perf_counter()
        size = tuple(ckpt.input_size)
        if size not in stacks:
            stacks[size] = FrameStack.load(sequence, range(0, last + 1), size, progress)
        engine = SequenceExplainer(model, ckpt, settings, name=name)
        context = engine.context(stacks[size])
        merged: AttributionResult | None = None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for t in tqdm(chosen, desc=f"IG {name} scenarios", unit="frame", disable=not progress, leave=False):
                r = engine.explain(stacks[size], range(t, t + 1), context=context, T_star=T_star, cache=cache,
                                   progress=False, data_label=data_label)
                if merged is None:
                    merged = r
                else:
                    merged.frames.extend(r.frames)
                    merged.seconds += r.seconds
        for w in {str(w.message): w for w in caught if "completeness" not in str(w.message)}.values():
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        message = completeness_warning(name, merged.frames, settings.warn_above, tolerance=settings.tolerance)
        if message:
            warnings.warn(message, stacklevel=2)
        results[name] = merged
        table = prediction_table(context, sequence, range(1, last + 1), name)
        tables.append(table)
        banner = out_of_distribution(ckpt, data_label, table, name=name)
        if banner:
            banners[name] = banner
        seconds[name] = time.perf_counter() - t0
    hits = (cache.hits - hits0) if cache is not None else 0
    return ScenarioRun(sequence=sequence, frames=frames or range(1, sequence.n_frames), scenarios=scenarios,
                       settings=settings, results=results, predictions=pd.concat(tables, ignore_index=True),
                       checkpoints={n: c for n, (_, c) in models.items()}, data_label=data_label, banners=banners,
                       seconds=seconds, cache_hits=hits, min_gap=min_gap)


def sheet_columns(run: ScenarioRun, which: str = "combined") -> list:
    """The columns of the scenario sheet (:func:`~avo_xai.viz.scenario_sheet.scenario_sheet`)."""
    from avo_xai.viz.scenario_sheet import SheetColumn

    clip = run.clip(which)
    cols = []
    for s in run.scenarios:
        if not s.found:
            cols.append(SheetColumn(title=s.title, frame=None, image=None, note=s.reason))
            continue
        cols.append(SheetColumn(title=s.title, frame=s.frame, image=run.sequence.load_rgb(s.frame),
                                overlays={m: run.overlay(m, s.frame, clip, which) for m in run.models},
                                captions={m: panel_caption(run.prediction(m, s.frame)) for m in run.models}))
    return cols


# -- the result folder ------------------------------------------------------------------------------
def report_figures(folder: ResultFolder) -> list[tuple[str, object]]:
    return [("scenario_sheet", image_sheet([("", folder.image(folder / "scenarios.png"))], width_in=12.0))]


def report_sections(folder: ResultFolder, layout: Layout) -> list[Section]:
    """The report sections of a scenarios result folder, from its files alone."""
    p = folder.parameters("seq", "dpi")
    scen = folder.csv("scenarios.csv")
    summary = folder.csv("prediction_summary.csv", required=False)
    missing = [f"{r['kind']}: not found ({r['reason']})" for _, r in scen.iterrows() if pd.isna(r["frame"])]
    banners = folder.banners()
    shown = scen[[c for c in scen.columns if c in ("kind", "frame", "score", "reason")
                  or c.endswith(("_speed_error_m", "_yaw_error_deg"))]]
    errors = folder / "errors.png"
    return [
        Section(f"Scenarios: sequence {p['seq']}", banners=banners, notes=missing, text=[
            "The six kinds of the paper's attribution figure, found from the ground-truth motion, the exposure and "
            "the moving-object masks; red is |attribution|, on one colour scale over every panel. Each overlay is "
            "captioned with the model's estimate, the ground truth and the error of that frame (speed in m a frame, "
            "yaw rate in deg a frame, positive to the right)."],
            figures=[Figure(folder.png_uri(folder / "scenarios.png", 1800),
                            f"sequence {p['seq']}: the scenario sheet (scenarios.png at {p['dpi']} dpi)")],
            tables=[table(shown, "scenarios (score: saturated share, yaw rate, largest |yaw rate| over the window or "
                                 "moving-object area share)", index=False)]),
        Section("The prediction beside its explanation", text=[
            "Where the estimate is wrong, the map explains a wrong pose: the models' per-frame speed against the "
            "ground truth and their errors, frames 1 through the last scenario frame (dotted: the scenario frames)."],
            figures=[Figure(folder.png_uri(errors), "per-frame speed and errors")] if errors.is_file() else [],
            tables=[table(summary, "per model", index=False)] if summary is not None else []),
        folder.provenance(),
    ]


KIND = register_kind(ResultKind(name="scenarios", sections=report_sections, figures=report_figures, figure_files=False,
                                title=lambda m: f"Scenarios: sequence {m['parameters']['seq']}"))


def write_scenarios(run: ScenarioRun, out, source, which: str = "combined", dpi: int = 300) -> Path:
    """The scenarios result folder: scenarios.csv, predictions.csv, prediction_summary.csv, the
    sheet as scenarios.png (``dpi``), the error timeline, each model's attributions, manifest
    and a self-contained report.html (rebuilt from the folder alone, as report --from does)."""
    from avo_xai.evaluation.prediction import prediction_summary
    from avo_xai.report.html import figure_to_png
    from avo_xai.viz.prediction_plot import error_timeline
    from avo_xai.viz.scenario_sheet import scenario_sheet

    seq = run.sequence.seq
    s = run.settings
    params = {"seq": seq, "frames": f"{run.frames.start}:{run.frames.stop}", "camera": run.sequence.camera,
              "min_gap": run.min_gap, "map": which, "clip_percentile": CLIP_PERCENTILE, "dpi": dpi, **s.to_dict()}
    with ResultWriter(KIND, out, params, checkpoints=run.checkpoints,
                      subtitle=f"{', '.join(run.models)} on {run.data_label or source.label}",
                      data={"source": source.label, "root": str(source.root),
                            "native_size": list(run.sequence.image_size)}) as w:
        for name, res in run.results.items():
            res.save(w.path(f"attributions/{name}"))
        w.table("scenarios.csv", run.table())
        w.table("predictions.csv", run.predictions)
        w.table("prediction_summary.csv", prediction_summary(run.predictions))
        fig = scenario_sheet(sheet_columns(run, which), run.models,
                             title=f"Sequence {seq}: {s.target_name} by {run.results[run.models[0]].method}, "
                                   f"{s.baseline_name} baseline, one colour scale (p{CLIP_PERCENTILE:g})")
        w.path("scenarios.png").write_bytes(figure_to_png(fig, dpi=dpi))
        marks = [x.frame for x in run.scenarios if x.found]
        timeline = error_timeline(run.predictions, marks=marks, title=f"sequence {seq}, frames 1:{max(marks) + 1}")
        w.path("errors.png").write_bytes(figure_to_png(timeline, dpi=110))
        w.extra(models=run.models, banners=list(run.banners.values()),
                scenarios=[{"kind": x.kind, "frame": x.frame, "reason": x.reason} for x in run.scenarios],
                timings={n: round(v, 2) for n, v in run.seconds.items()}, cache_hits=run.cache_hits)
    return Path(out)


__all__ = ["SCENARIOS", "TITLES", "Scenario", "ScenarioRun", "find_scenarios", "run_scenarios", "sheet_columns",
           "write_scenarios"]
