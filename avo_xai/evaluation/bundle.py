"""The result folder of ``avo-xai evaluate``: trajectories, metrics, tables, plots, report."""

from __future__ import annotations

import json
from pathlib import Path

from avo_xai._fs import atomic_dir
from avo_xai.data.poses import write_pose_file
from avo_xai.evaluation.evaluate import EvaluationResult
from avo_xai.report.html import figure_to_png, render_report
from avo_xai.report.sections import figures, sections
from avo_xai.results import build_manifest, checkpoint_record, write_manifest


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
        for seq, gt in result.ground_truth.items():
            if gt is not None:
                write_pose_file(tmp / "gt" / f"{seq}.txt", gt)
        records = [r.to_dict() for r in result.records]
        (tmp / "metrics.json").write_text(json.dumps(records, indent=2, allow_nan=False))
        t1 = result.table1()
        t1.to_csv(tmp / "table1.csv")
        (tmp / "table1.md").write_text(
            "t_rel (%) / r_rel (deg/100 m), KITTI segment metric (100-800 m)\n\n" + markdown_table(t1))
        for metric in ("t_rel_percent", "r_rel_deg_per_100m", "r_rel_deg_per_m", "ate_rmse_m"):
            result.table(metric).to_csv(tmp / f"{metric}.csv")
        params = {"sequences": sorted(result.ground_truth), "backend": result.backend,
                  "models": list(result.checkpoints)}
        manifest = build_manifest("evaluate", params,
                                  checkpoints={n: checkpoint_record(c) for n, c in result.checkpoints.items()},
                                  data={"source": source.label, "root": str(source.root)})
        write_manifest(tmp, manifest)
        for name, fig in figures(tmp):
            (tmp / f"{name}.png").write_bytes(figure_to_png(fig))
        render_report(tmp / "report.html", "Odometry evaluation", sections(tmp), subtitle=source.label)
    return Path(out)
