"""Report sections rebuilt from result folders alone (never from live objects), so that every
command's own report and ``avo-xai report --from`` show the same thing without recomputing."""

from __future__ import annotations

import base64
import json
from pathlib import Path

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
from avo_xai.results import read_manifest
from avo_xai.viz.plots import image_sheet, loss_figure, timeline_figure
from avo_xai.viz.trajectories import plot_trajectories

KINDS = ("saliency", "loss", "consistency", "evaluate")


def _csv(folder: Path, name: str) -> pd.DataFrame | None:
    p = folder / name
    return pd.read_csv(p) if p.is_file() else None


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
    """(name, matplotlib figure) pairs of a result folder."""
    folder = Path(folder)
    m = read_manifest(folder, KINDS)
    kind = m["kind"]
    out = []
    if kind == "saliency":
        panels = sorted((folder / "panels").glob("*.png"))
        pick = [panels[0], panels[len(panels) // 2], panels[-1]] if len(panels) >= 3 else panels
        imgs = [(f"frame {int(p.stem)}", cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)) for p in pick]
        out.append(("saliency_panels", image_sheet(imgs)))
    elif kind == "loss":
        t = _csv(folder, "loss.csv")
        mv = _csv(folder, "moving_area.csv")
        series = mv.set_index("frame")["moving_area"] if mv is not None else None
        out.append(("loss_trace", loss_figure(t, series, title=f"sequence {m['parameters']['seq']}")))
    elif kind == "consistency":
        top = _csv(folder, "top.csv")
        colors = {k: tuple(v) for k, v in json.loads((folder / "categories.json").read_text()).items()}
        out.append(("timeline", timeline_figure(top, colors, title=f"top salient category, sequence "
                                                                  f"{m['parameters']['seq']}")))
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
def sections(folder: str | Path, compact: bool = False) -> list[Section]:
    """The report sections of a result folder; ``compact`` leaves out animations and per-frame
    tables (for assembled reports that should stay small)."""
    folder = Path(folder)
    m = read_manifest(folder, KINDS)
    builder = {"saliency": _saliency, "loss": _loss, "consistency": _consistency, "evaluate": _evaluate}[m["kind"]]
    return builder(folder, m, compact)


def _moving(folder: Path, origin: str) -> list[Section]:
    mv = _csv(folder, "moving_share_summary.csv")
    if mv is None:
        return []
    return [Section("Moving-object share", text=[
        f"Share of attribution mass on moving-object pixels ({origin}) against the share of the image they "
        "cover, over frames with moving objects in view; a ratio below 1 means the model looks at moving "
        "objects less than their area would suggest."], tables=[table(mv, index=False)])]


def _saliency(folder: Path, m: dict, compact: bool) -> list[Section]:
    p = m["parameters"]
    comp = _csv(folder, "completeness.csv")
    anim = next(iter(sorted(folder.glob("saliency.*"))), None)
    figs = _figure_sections(folder)
    if anim is not None and not compact:
        mime = "image/gif" if anim.suffix == ".gif" else "video/mp4"
        figs.append(Figure(f"data:{mime};base64," + base64.b64encode(anim.read_bytes()).decode("ascii"),
                           f"animation of frames {p['frames']}"))
    summary = comp.groupby("model")["completeness"].agg(["median", "max"]).reset_index()
    timings = pd.DataFrame(m.get("timings", {})).T.reset_index(names="model")
    return [
        Section(f"Saliency: sequence {p['seq']}, frames {p['frames']}", text=[
            f"Integrated gradients of {p['target']} with the {p['baseline']} baseline, {p['steps']} steps. Red "
            "intensity is |attribution| summed over colour channels and over both frames of the pair, upsampled "
            f"to the native frame size; one colour scale (the {p['clip_percentile']:g}th percentile, "
            f"{p['clip_value']:.3g}) is shared by every frame and model."], figures=figs),
        *_moving(folder, m.get("moving_origin", "")),
        Section("Completeness", text=[
            "|sum(attr) - (F(x) - F(baseline))| / |F(x) - F(baseline)| per frame. Integration error dominates: "
            "raise --steps or pass --tolerance to shrink it."],
            notes=[f"{int((comp['completeness'] > p.get('warn_above', 0.05)).sum())} frames above "
                   f"{p.get('warn_above', 0.05):.0%}"] if (comp["completeness"] > p.get("warn_above", 0.05)).any() else [],
            tables=[table(summary, index=False)] + ([] if compact else [table(comp, index=False)])),
        Section("Timings", tables=[table(timings, index=False)]),
        _provenance(m),
    ]


def _loss(folder: Path, m: dict, compact: bool) -> list[Section]:
    p = m["parameters"]
    return [
        Section(f"Loss trace: sequence {p['seq']}, frames {p['frames']}", text=[
            "The paper's frame-to-frame loss 1/2 g^T Sigma^-1 g (each checkpoint's training covariance) per "
            f"model; shaded: the share of the image covered by {m.get('moving_origin', 'moving objects')}. "
            "The share_ columns split the loss among the axes x y z rx ry rz (translation first)."],
            figures=_figure_sections(folder), tables=[table(_csv(folder, "fluctuation.csv"), "fluctuation per model",
                                                            index=False)]),
        *([] if compact else [Section("Per-frame values", tables=[table(_csv(folder, "loss.csv"), index=False)])]),
        _provenance(m),
    ]


def _consistency(folder: Path, m: dict, compact: bool) -> list[Section]:
    p = m["parameters"]
    return [
        Section(f"Salient-category consistency: sequence {p['seq']}, frames {p['frames']}", text=[
            f"For each frame the category with the largest share of attribution mass ({m.get('origin', '')}); "
            "switches count changes of the top category between consecutive frames, entropy is that of the "
            "top-category distribution (bits)."], notes=m.get("notes", []),
            figures=_figure_sections(folder), tables=[table(_csv(folder, "summary.csv"), "summary per model",
                                                            index=False)]),
        *_moving(folder, m.get("moving_origin", "")),
        Section("Mean share, area share and density per category", tables=[table(_csv(folder, "category_means.csv"),
                                                                                  index=False)]),
        _provenance(m),
    ]


def _evaluate(folder: Path, m: dict, compact: bool) -> list[Section]:
    t1 = pd.read_csv(folder / "table1.csv", index_col=0)
    records = json.loads((folder / "metrics.json").read_text())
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
