"""Report sections rebuilt from result folders alone (never from live objects), so that every
command's own report and ``avo-xai report --from`` show the same thing without recomputing."""

from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import cv2
import pandas as pd

from avo_xai.data.poses import read_pose_file
from avo_xai.report.html import (
    Figure,
    Section,
    figure_to_png,
    key_values,
    png_data_uri,
    table,
)
from avo_xai.errors import AvoXaiError, ResultError
from avo_xai.report.trust_sections import linked_trust, trust_figures, trust_sections
from avo_xai.results import MANIFEST, read_manifest
from avo_xai.viz.plots import image_sheet, loss_figure, timeline_figure
from avo_xai.viz.trajectories import plot_trajectories

KINDS = ("saliency", "loss", "consistency", "evaluate", "trust", "scenarios")


_RERUN = "rerun the command that wrote the folder"

# the columns each table must have for the report (numbers where a number is computed with)
_COLUMNS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "completeness.csv": (("model", "completeness"), ("completeness",)),
    "loss.csv": (("model", "frame", "loss"), ("frame", "loss")),
    "moving_area.csv": (("frame", "moving_area"), ("frame", "moving_area")),
    "fluctuation.csv": (("model",), ()),
    "top.csv": (("model", "frame", "category"), ("frame",)),
    "summary.csv": (("model",), ()),
    "category_means.csv": (("model", "category"), ()),
    "moving_share_summary.csv": (("model", "mean_share", "mean_area", "share_to_area_ratio"),
                                 ("mean_share", "mean_area", "share_to_area_ratio")),
    # paired model differences with block-bootstrap intervals (absent in folders of older versions)
    "moving_share_differences.csv": (("model_a", "model_b", "difference", "ci_low", "ci_high"),
                                     ("difference", "ci_low", "ci_high")),
    "differences.csv": (("model_a", "model_b", "statistic", "difference", "ci_low", "ci_high"),
                        ("difference", "ci_low", "ci_high")),
    "fluctuation_differences.csv": (("model_a", "model_b", "statistic", "difference", "ci_low", "ci_high"),
                                    ("difference", "ci_low", "ci_high")),
}


def _csv(folder: Path, name: str, required: bool = True, **read_kwargs) -> pd.DataFrame | None:
    """A table of a result folder, checked: a missing required table, one that does not parse
    and one without the columns the report uses raise :class:`ResultError` naming the file."""
    p = folder / name
    if not p.is_file():
        if required:
            raise ResultError(f"{p} is missing, so {folder} is an incomplete result; {_RERUN}")
        return None
    try:
        df = pd.read_csv(p, **read_kwargs)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ResultError(f"{p} is not a readable CSV table ({first}); {_RERUN}") from None
    columns, numeric = _COLUMNS.get(name, ((), ()))
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ResultError(f"{p} lacks the column{'s' if len(missing) > 1 else ''} {', '.join(missing)}; {_RERUN}")
    for c in numeric:  # an empty table (one model: no differences) has nothing to check
        if len(df) and not pd.api.types.is_numeric_dtype(df[c]):
            raise ResultError(f"{p} has non-numbers in column {c}; {_RERUN}")
    return df


def _json(folder: Path, name: str, kind: type):
    p = folder / name
    if not p.is_file():
        raise ResultError(f"{p} is missing, so {folder} is an incomplete result; {_RERUN}")
    try:
        value = json.loads(p.read_text())
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        raise ResultError(f"{p} is not valid JSON ({err}); {_RERUN}") from None
    if not isinstance(value, kind):
        raise ResultError(f"{p} holds a JSON {type(value).__name__}, not a {kind.__name__}; {_RERUN}")
    return value


def _parameters(folder: Path, m: dict, *keys: str) -> dict:
    """The manifest's parameters, with the keys a section needs."""
    p = m.get("parameters")
    missing = list(keys) if not isinstance(p, dict) else [k for k in keys if k not in p]
    if missing:
        raise ResultError(f"{folder / MANIFEST} lacks the parameter{'s' if len(missing) > 1 else ''} "
                          f"{', '.join(missing)}; {_RERUN}")
    return p


def _image(path: Path):
    img = cv2.imread(str(path))
    if img is None:
        raise ResultError(f"{path} is not a readable image; {_RERUN}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


# what a damaged folder can still raise past the checks above (a value of the wrong type, a
# category without a colour): reported as one line naming the folder instead of a traceback
_DAMAGE = (KeyError, IndexError, TypeError, ValueError, AttributeError, cv2.error)


def _damaged(folder: Path, err: Exception) -> ResultError:
    return ResultError(f"{folder} is a damaged result ({type(err).__name__}: {err}); {_RERUN}")


def _provenance(manifest: dict) -> Section:
    ck = {f"{n} checkpoint": f"{c.get('path')} (sha256 {c.get('sha256')})" for n, c in manifest.get("checkpoints", {}).items()}
    data = {f"data {k}": v for k, v in manifest.get("data", {}).items()}
    versions = ", ".join(f"{k} {v}" for k, v in manifest.get("versions", {}).items())
    return Section("Parameters and provenance", tables=[
        key_values(manifest.get("parameters", {}), "parameters"),
        key_values(ck | data | {"command": manifest.get("command"), "created": manifest.get("created"),
                                "versions": versions}, "provenance")])


# -- figures (also the PNG sheets) ---------------------------------------------------------------
def figures(folder: str | Path) -> list[tuple[str, object]]:
    """(name, matplotlib figure) pairs of a result folder; a damaged folder raises
    :class:`ResultError` naming the file."""
    folder = Path(folder)
    m = read_manifest(folder, KINDS)
    try:
        return _figures(folder, m)
    except AvoXaiError:
        raise
    except _DAMAGE as err:
        raise _damaged(folder, err) from None


def _figures(folder: Path, m: dict) -> list[tuple[str, object]]:
    kind = m["kind"]
    out = []
    if kind == "saliency":
        panels = sorted((folder / "panels").glob("*.png"))
        pick = [panels[0], panels[len(panels) // 2], panels[-1]] if len(panels) >= 3 else panels
        if not pick:
            raise ResultError(f"{folder / 'panels'} holds no PNG panels, so {folder} is an incomplete result; "
                              f"{_RERUN}")
        imgs = [(f"frame {int(p.stem)}" if p.stem.isdigit() else p.stem, _image(p)) for p in pick]
        out.append(("saliency_panels", image_sheet(imgs)))
    elif kind == "loss":
        seq = _parameters(folder, m, "seq")["seq"]
        t = _csv(folder, "loss.csv")
        mv = _csv(folder, "moving_area.csv", required=False)
        series = mv.set_index("frame")["moving_area"] if mv is not None else None
        out.append(("loss_trace", loss_figure(t, series, title=f"sequence {seq}")))
    elif kind == "consistency":
        seq = _parameters(folder, m, "seq")["seq"]
        top = _csv(folder, "top.csv")
        colors = {k: tuple(v) for k, v in _json(folder, "categories.json", dict).items()}
        unknown = sorted(set(top["category"].astype(str)) - set(colors))
        if unknown:
            raise ResultError(f"{folder / 'top.csv'} names categories that {folder / 'categories.json'} has no "
                              f"colour for ({', '.join(unknown[:5])}); {_RERUN}")
        out.append(("timeline", timeline_figure(top, colors, title=f"top salient category, sequence {seq}")))
    elif kind == "trust":
        out.extend(trust_figures(folder))
    elif kind == "scenarios":
        out.append(("scenario_sheet", image_sheet([("", _image(folder / "scenarios.png"))], width_in=12.0)))
    elif kind == "evaluate":
        for gt_file in sorted((folder / "gt").glob("*.txt")):
            seq = gt_file.stem
            est = {d.name: read_pose_file(d / f"{seq}.txt").poses for d in sorted(folder.iterdir())
                   if d.is_dir() and (d / f"{seq}.txt").is_file() and d.name != "gt"}
            out.append((f"trajectory_{seq}", plot_trajectories(read_pose_file(gt_file).poses, est,
                                                               title=f"sequence {seq}")))
    return out


def _figure_sections(folder: Path) -> list[Figure]:
    return [Figure(png_data_uri(figure_to_png(fig)), name.replace("_", " ")) for name, fig in figures(folder)]


# -- sections -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """How a folder's sections go into a page: ``compact`` leaves out animations, viewers and
    per-frame tables; ``report_dir`` is where the page goes (panels that are not embedded are
    linked relative to it; default: the folder); ``viewer_id`` tells the page's viewers apart."""

    compact: bool = False
    report_dir: Path | None = None
    viewer_id: str = "frame-viewer"


def sections(folder: str | Path, compact: bool = False, layout: Layout | None = None) -> list[Section]:
    """The report sections of a result folder, laid out by ``layout`` (or ``compact``)."""
    folder = Path(folder)
    layout = layout or Layout(compact=compact)
    m = read_manifest(folder, KINDS)
    builder = {"saliency": _saliency, "loss": _loss, "consistency": _consistency, "evaluate": _evaluate,
               "trust": _trust, "scenarios": _scenarios}[m["kind"]]
    try:
        return builder(folder, m, layout)
    except AvoXaiError:
        raise
    except _DAMAGE as err:
        raise _damaged(folder, err) from None


# -- intervals ------------------------------------------------------------------------------------
#: what the intervals of every report are (one sentence, for any section that shows them)
INTERVALS_NOTE = ("Intervals are circular block-bootstrap percentile intervals over frames (blocks of "
                  "consecutive frames, since neighbouring frames are correlated; percentiles widened for the "
                  "number of blocks); a difference is the first model minus the second, both resampled on the "
                  "same frames.")


def _num(v: float) -> str:
    return "n/a" if pd.isna(v) else f"{v:.3g}"


def difference_sentence(row) -> str:
    """``avo - deepvo: -0.12 [95 % CI -0.3, 0.05]: no significant difference`` for one row of a
    differences table (with ``statistic, `` in front when the row names one)."""
    level = row.get("level", 0.95)
    level = 0.95 if pd.isna(level) else float(level)
    lo, hi = row["ci_low"], row["ci_high"]
    if pd.isna(lo) or pd.isna(hi):
        verdict = "no interval (too few frames)"
    else:
        verdict = "significant" if lo > 0 or hi < 0 else "no significant difference"
    head = f"{row['statistic']}, " if "statistic" in row and not pd.isna(row["statistic"]) else ""
    return (f"{head}{row['model_a']} - {row['model_b']}: {_num(row['difference'])} "
            f"[{100 * level:g} % CI {_num(lo)}, {_num(hi)}]: {verdict}")


def _differences(folder: Path, name: str, named: bool = True) -> list[str]:
    """The sentences of a differences table, or none when the folder predates it."""
    df = _csv(folder, name, required=False)
    if df is None:
        return []
    if not named:
        df = df.drop(columns="statistic", errors="ignore")
    return [difference_sentence(r) for _, r in df.iterrows()]


def _moving(folder: Path, origin: str) -> list[Section]:
    mv = _csv(folder, "moving_share_summary.csv", required=False)
    if mv is None:
        return []
    diffs = _differences(folder, "moving_share_differences.csv", named=False)
    ci = [INTERVALS_NOTE + " ci_low and ci_high bound the ratio."] if "ci_low" in mv.columns else []
    return [Section("Moving-object share", text=[
        f"Share of attribution mass on moving-object pixels ({origin}) against the share of the image they "
        "cover, over frames with moving objects in view; a ratio below 1 means the model looks at moving "
        "objects less than their area would suggest.", *ci,
        *(["Difference of the ratio between models:"] + diffs if diffs else [])], tables=[table(mv, index=False)])]


def _saliency(folder: Path, m: dict, layout: Layout) -> list[Section]:
    compact = layout.compact
    from avo_xai.report.frame_viewer import ANIMATION_BUDGET, per_frame_table, prediction_sections, viewer_section

    p = _parameters(folder, m, "seq", "frames", "target", "baseline", "steps", "clip_percentile", "clip_value")
    comp = _csv(folder, "completeness.csv")
    banners = _banners(folder, m)
    anim = next(iter(sorted(folder.glob("saliency.*"))), None)
    figs = _figure_sections(folder)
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
    methods = m.get("methods") or ["ig"]
    ig = methods == ["ig"]
    agg = {"completeness": ["median", "max"]} if ig else {}
    if "covered_share" in comp.columns:
        agg["covered_share"] = ["median", "min"]
    summary = comp.groupby("model").agg(agg) if agg else comp.groupby("model").size().to_frame("frames")
    summary.columns = [" ".join(c) if isinstance(c, tuple) else c for c in summary.columns]
    summary = summary.reset_index()
    timings = pd.DataFrame(m.get("timings", {})).T.reset_index(names="model")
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
            f"{what} of {p['target']} with the {p['baseline']} baseline, {p['steps']} steps. {colour} upsampled "
            f"to the native frame size; one colour scale (the {p['clip_percentile']:g}th percentile, "
            f"{p['clip_value']:.3g}) is shared by every frame and model."], figures=figs, links=anim_links,
            banners=banners),
        *([] if compact else [viewer_section(folder, report_dir=layout.report_dir, viewer_id=layout.viewer_id)]),
        *prediction_sections(folder, compact),
        *_moving(folder, m.get("moving_origin", "")),
        *linked_trust(folder),
        Section("Completeness and coverage", text=[
            "Completeness: |sum(attr) - (F(x) - F(baseline))| / |F(x) - F(baseline)| per frame (integration "
            "error; raise --steps or pass --tolerance). Covered share: (F(x) - F(baseline)) / F(x), the part of "
            "the output that the attribution explains at all; the rest is what the baseline pair already gives "
            "(through the recurrent state, for instance; the static baseline leaves only the motion)."],
            notes=comp_notes, tables=[table(summary, index=False)] + ([] if compact else
                                                                      [per_frame_table(comp, "completeness.csv")])),
        Section("Timings", tables=[table(timings, index=False)]),
        _provenance(m),
    ]


def _png_uri(path: Path, width: int | None = None) -> str:
    """A PNG of the folder as a data URI, shrunk to ``width`` pixels (a print-resolution sheet
    in a page)."""
    img = cv2.imread(str(path))
    if img is None:
        raise ResultError(f"{path} is not a readable image; {_RERUN}")
    if width is not None and img.shape[1] > width:
        img = cv2.resize(img, (width, round(img.shape[0] * width / img.shape[1])), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".png", img)
    return png_data_uri(buf.tobytes())


def _scenarios(folder: Path, m: dict, layout: Layout) -> list[Section]:
    p = _parameters(folder, m, "seq", "dpi")
    scen = _csv(folder, "scenarios.csv")
    summary = _csv(folder, "prediction_summary.csv", required=False)
    missing = [f"{r['kind']}: not found ({r['reason']})" for _, r in scen.iterrows() if pd.isna(r["frame"])]
    banners = _banners(folder, m)
    shown = scen[[c for c in scen.columns if c in ("kind", "frame", "score", "reason")
                  or c.endswith(("_speed_error_m", "_yaw_error_deg"))]]
    errors = folder / "errors.png"
    return [
        Section(f"Scenarios: sequence {p['seq']}", banners=banners, notes=missing, text=[
            "The six kinds of the paper's attribution figure, found from the ground-truth motion, the exposure and "
            "the moving-object masks; red is |attribution|, on one colour scale over every panel. Each overlay is "
            "captioned with the model's estimate, the ground truth and the error of that frame (speed in m a frame, "
            "yaw rate in deg a frame, positive to the right)."],
            figures=[Figure(_png_uri(folder / "scenarios.png", 1800),
                            f"sequence {p['seq']}: the scenario sheet (scenarios.png at {p['dpi']} dpi)")],
            tables=[table(shown, "scenarios (score: saturated share, yaw rate, largest |yaw rate| over the window or "
                                 "moving-object area share)", index=False)]),
        Section("The prediction beside its explanation", text=[
            "Where the estimate is wrong, the map explains a wrong pose: the models' per-frame speed against the "
            "ground truth and their errors, frames 1 through the last scenario frame (dotted: the scenario frames)."],
            figures=[Figure(_png_uri(errors), "per-frame speed and errors")] if errors.is_file() else [],
            tables=[table(summary, "per model", index=False)] if summary is not None else []),
        _provenance(m),
    ]


def _trust(folder: Path, m: dict, layout: Layout) -> list[Section]:
    compact = layout.compact
    return [*trust_sections(folder, m, compact, _csv, difference_sentence, INTERVALS_NOTE), _provenance(m)]


def _loss(folder: Path, m: dict, layout: Layout) -> list[Section]:
    compact = layout.compact
    p = _parameters(folder, m, "seq", "frames")
    return [
        Section(f"Loss trace: sequence {p['seq']}, frames {p['frames']}", text=[
            "The paper's frame-to-frame loss 1/2 g^T Sigma^-1 g (each checkpoint's training covariance) per "
            f"model; shaded: the share of the image covered by {m.get('moving_origin', 'moving objects')}. "
            "The share_ columns split the loss among the axes x y z rx ry rz (translation first).",
            *_interval_text(folder, "fluctuation_differences.csv")],
            figures=_figure_sections(folder), tables=[table(_csv(folder, "fluctuation.csv"), "fluctuation per model",
                                                            index=False)]),
        *([] if compact else [Section("Per-frame values", tables=[table(_csv(folder, "loss.csv"), index=False)])]),
        _provenance(m),
    ]


def _interval_text(folder: Path, name: str) -> list[str]:
    """What the intervals are and one sentence per model difference (nothing for older folders)."""
    diffs = _differences(folder, name)
    return [INTERVALS_NOTE + " Differences between models:", *diffs] if diffs else []


def _banners(folder: Path, m: dict) -> list[str]:
    """The manifest's banners (a model used outside its training data), checked."""
    banners = m.get("banners", [])
    if not isinstance(banners, list) or not all(isinstance(b, str) for b in banners):
        raise ResultError(f"{folder / MANIFEST} has a 'banners' entry that is not a list of sentences; {_RERUN}")
    return banners


def _consistency(folder: Path, m: dict, layout: Layout) -> list[Section]:
    compact = layout.compact
    from avo_xai.report.frame_viewer import prediction_sections

    p = _parameters(folder, m, "seq", "frames")
    return [
        Section(f"Salient-category consistency: sequence {p['seq']}, frames {p['frames']}", banners=_banners(folder, m),
                text=[
            f"For each frame the category with the largest share of attribution mass ({m.get('origin', '')}); "
            "switches count changes of the top category between consecutive frames, entropy is that of the "
            "top-category distribution (bits).", *_interval_text(folder, "differences.csv")],
            notes=m.get("notes", []),
            figures=_figure_sections(folder), tables=[table(_csv(folder, "summary.csv"), "summary per model",
                                                            index=False)]),
        *prediction_sections(folder, compact, viewer=False),  # a consistency report has no frame viewer
        *_moving(folder, m.get("moving_origin", "")),
        Section("Mean share, area share and density per category", tables=[table(_csv(folder, "category_means.csv"),
                                                                                  index=False)]),
        _provenance(m),
    ]


def _evaluate(folder: Path, m: dict, layout: Layout) -> list[Section]:
    t1 = _csv(folder, "table1.csv", index_col=0)
    records = _json(folder, "metrics.json", list)
    if not all(isinstance(r, dict) and "model" in r and "seq" in r for r in records):
        raise ResultError(f"{folder / 'metrics.json'} is not a list of records with model and seq; {_RERUN}")
    keep = ["model", "seq", "t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m", "ate_rmse_m",
            "rpe_trans_m", "rpe_rot_deg", "note"]
    notes = [f"{r['model']} on {r['seq']}: {r['note']}" for r in records if r.get("note")]
    return [
        Section("Table 1: KITTI odometry metric", notes=notes, text=[
            "t_rel in % and r_rel in deg/100 m, averaged over all segments of 100-800 m starting every 10 frames "
            "(KITTI devkit); 'zero-motion' is the baseline that never moves."], tables=[table(t1, float_format=None)]),
        Section("All metrics", tables=[table(pd.DataFrame([{k: r.get(k) for k in keep} for r in records]), index=False)]),
        Section("Trajectories (x-z plane)", figures=_figure_sections(folder)),
        _provenance(m),
    ]
