"""The result folder of ``avo-xai evaluate``: trajectories, metrics, tables, plots, report."""

from __future__ import annotations

import json
from pathlib import Path

from avo_xai._fs import atomic_dir
from avo_xai.data.poses import write_pose_file
from avo_xai.evaluation.evaluate import ZERO_MOTION, EvaluationResult
from avo_xai.report.html import Section, figure_to_png, key_values, png_data_uri, render_report, table
from avo_xai.results import build_manifest, checkpoint_record, write_manifest
from avo_xai.viz.trajectories import plot_trajectories


def markdown_table(df) -> str:
    """A GitHub-flavoured Markdown table (written by hand: pandas needs tabulate for this)."""
    cols = [df.index.name or ""] + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        lines.append("| " + " | ".join([str(idx)] + [str(v) for v in row.values]) + " |")
    return "\n".join(lines) + "\n"


def write_evaluation(result: EvaluationResult, out: str | Path, source) -> Path:
    """Write the bundle atomically (nothing appears at ``out`` unless all of it was written)."""
    with atomic_dir(out) as tmp:
        for (name, seq), pred in result.predictions.items():
            write_pose_file(tmp / name / f"{seq}.txt", pred.poses)
        records = [r.to_dict() for r in result.records]
        (tmp / "metrics.json").write_text(json.dumps(records, indent=2, allow_nan=False))
        t1 = result.table1()
        t1.to_csv(tmp / "table1.csv")
        (tmp / "table1.md").write_text(
            "t_rel (%) / r_rel (deg/100 m), KITTI segment metric (100-800 m)\n\n" + markdown_table(t1))
        for metric in ("t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m", "ate_rmse_m"):
            result.table(metric).to_csv(tmp / f"{metric}.csv")
        figures = []
        for seq, gt in result.ground_truth.items():
            est = {n: p.poses for (n, s), p in result.predictions.items() if s == seq}
            png = figure_to_png(plot_trajectories(gt, est, title=f"sequence {seq}"))
            (tmp / f"trajectory_{seq}.png").write_bytes(png)
            figures.append((seq, png))
        params = {"sequences": sorted(result.ground_truth), "backend": result.backend,
                  "models": list(result.checkpoints)}
        manifest = build_manifest("evaluate", params,
                                  checkpoints={n: checkpoint_record(c) for n, c in result.checkpoints.items()},
                                  data={"source": source.label, "root": str(source.root)})
        write_manifest(tmp, manifest)
        sections = [
            Section("Table 1: KITTI odometry metric", text=[
                "t_rel in % and r_rel in deg/100 m, averaged over all segments of 100-800 m starting every "
                f"10 frames (KITTI devkit). '{ZERO_MOTION}' is the baseline that never moves."],
                tables=[table(t1, float_format=None)]),
            Section("All metrics", tables=[table(_flat(records), index=False)]),
            Section("Trajectories (x-z plane)", figures=[_fig(png, f"sequence {s}") for s, png in figures]),
            Section("Provenance", tables=[key_values({"data": source.label, "backend": result.backend,
                                                      **{f"{n} sha256": c.sha256 for n, c in result.checkpoints.items()},
                                                      "command": manifest["command"]})]),
        ]
        notes = [f"{r.model} on {r.seq}: {r.note}" for r in result.records if r.note]
        if notes:
            sections[0].notes = notes
        render_report(tmp / "report.html", "Odometry evaluation", sections, subtitle=source.label)
    return Path(out)


def _fig(png: bytes, caption: str):
    from avo_xai.report.html import Figure

    return Figure(png_data_uri(png), caption)


def _flat(records):
    import pandas as pd

    keep = ["model", "seq", "t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m", "ate_rmse_m",
            "rpe_trans_m", "rpe_rot_deg", "note"]
    return pd.DataFrame([{k: r.get(k) for k in keep} for r in records])
