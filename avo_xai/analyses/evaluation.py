"""The result folder of ``avo-xai evaluate``: trajectories as KITTI pose files, metrics, the
Table-1 comparison, trajectory plots and the report."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from avo_xai.data.poses import read_pose_file, write_pose_file
from avo_xai.errors import ResultError
from avo_xai.evaluation.evaluate import EvaluationResult
from avo_xai.report.folder import RERUN, Layout, ResultFolder
from avo_xai.report.html import Section, table
from avo_xai.report.writer import ResultWriter
from avo_xai.results import ResultKind, register_kind
from avo_xai.viz.trajectories import plot_trajectories


def markdown_table(df) -> str:
    """A GitHub-flavoured Markdown table (written by hand: pandas needs tabulate for this)."""
    cols = [df.index.name or ""] + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        lines.append("| " + " | ".join([str(idx)] + [str(v) for v in row.values]) + " |")
    return "\n".join(lines) + "\n"


def report_figures(folder: ResultFolder) -> list[tuple[str, object]]:
    """The x-z trajectory of every model beside the ground truth, one figure a sequence."""
    out = []
    for gt_file in sorted((folder / "gt").glob("*.txt")):
        seq = gt_file.stem
        est = {d.name: read_pose_file(d / f"{seq}.txt").poses for d in sorted(folder.path.iterdir())
               if d.is_dir() and (d / f"{seq}.txt").is_file() and d.name != "gt"}
        out.append((f"trajectory_{seq}", plot_trajectories(read_pose_file(gt_file).poses, est, title=f"sequence {seq}")))
    return out


def report_sections(folder: ResultFolder, layout: Layout) -> list[Section]:
    """The report sections of an evaluate result folder, from its files alone."""
    t1 = folder.csv("table1.csv", index_col=0)
    records = folder.json("metrics.json", list)
    if not all(isinstance(r, dict) and "model" in r and "seq" in r for r in records):
        raise ResultError(f"{folder / 'metrics.json'} is not a list of records with model and seq; {RERUN}")
    keep = ["model", "seq", "t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m", "ate_rmse_m",
            "rpe_trans_m", "rpe_rot_deg", "note"]
    notes = [f"{r['model']} on {r['seq']}: {r['note']}" for r in records if r.get("note")]
    return [
        Section("Table 1: KITTI odometry metric", notes=notes, text=[
            "t_rel in % and r_rel in deg/100 m, averaged over all segments of 100-800 m starting every 10 frames "
            "(KITTI devkit); 'zero-motion' is the baseline that never moves."], tables=[table(t1, float_format=None)]),
        Section("All metrics", tables=[table(pd.DataFrame([{k: r.get(k) for k in keep} for r in records]), index=False)]),
        Section("Trajectories (x-z plane)", figures=folder.figure_sections()),
        folder.provenance(),
    ]


KIND = register_kind(ResultKind(name="evaluate", sections=report_sections, figures=report_figures, figure_dpi=110,
                                title=lambda m: "Odometry evaluation"))


def write_evaluation(result: EvaluationResult, out: str | Path, source) -> Path:
    """Write the bundle atomically (nothing appears at ``out`` unless all of it was written)."""
    params = {"sequences": sorted(result.ground_truth), "backend": result.backend, "models": list(result.checkpoints)}
    with ResultWriter(KIND, out, params, checkpoints=result.checkpoints, subtitle=source.label,
                      data={"source": source.label, "root": str(source.root)}) as w:
        for (name, seq), pred in result.predictions.items():
            write_pose_file(w.path(f"{name}/{seq}.txt"), pred.poses)
        for seq, gt in result.ground_truth.items():
            if gt is not None:
                write_pose_file(w.path(f"gt/{seq}.txt"), gt)
        w.path("metrics.json").write_text(json.dumps([r.to_dict() for r in result.records], indent=2, allow_nan=False))
        t1 = result.table1()
        w.table("table1.csv", t1, index=True)
        w.path("table1.md").write_text(
            "t_rel (%) / r_rel (deg/100 m), KITTI segment metric (100-800 m)\n\n" + markdown_table(t1))
        for metric in ("t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m", "ate_rmse_m"):
            w.table(f"{metric}.csv", result.table(metric), index=True)
    return Path(out)
