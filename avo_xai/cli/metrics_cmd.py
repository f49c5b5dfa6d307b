"""``avo-xai metrics``: KITTI odometry metrics, ATE and RPE of one estimated trajectory."""

from __future__ import annotations

import json
from pathlib import Path

import click

from avo_xai import __version__
from avo_xai._fs import OUTPUT_KEY, atomic_file, check_output_file
from avo_xai.evaluation.alignment import ALIGN_MODES
from avo_xai.evaluation.metrics import OdometryMetrics, evaluate_pose_files


def _fmt(value: float | None, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def render_table(metrics: OdometryMetrics) -> str:
    """A small plain-text table of the metrics and the per-length breakdown."""
    m = metrics
    lines = [
        f"frames {m.n_frames}, path {m.path_length_m:.1f} m, segments {m.n_segments}, "
        f"alignment {m.alignment}",
        # an estimate that skips frames: what the metrics left out
        f"  estimate frames {m.n_estimate_frames} ({m.n_missing_frames} missing), segments "
        f"skipped {m.n_segments_skipped} (first or last frame missing), RPE pairs {m.n_rpe_pairs}",
        f"  t_rel        {_fmt(m.t_rel_percent):>10} %",
        f"  r_rel        {_fmt(m.r_rel_deg_per_100m):>10} deg/100m"
        f"   ({_fmt(m.r_rel_deg_per_m, 6)} deg/m)",
        f"  ATE RMSE     {_fmt(m.ate_rmse_m):>10} m",
        f"  RPE trans    {_fmt(m.rpe_trans_m):>10} m   (mean over 1-frame steps)",
        f"  RPE rot      {_fmt(m.rpe_rot_deg):>10} deg",
    ]
    if m.note:
        lines.append(f"  note: {m.note}")
    lines.append("  length_m  segments   t_rel_%  r_rel_deg/100m")
    for b in m.per_length:
        lines.append(f"  {b.length_m:8.0f}  {b.n_segments:8d}  {_fmt(b.t_rel_percent):>8}  "
                     f"{_fmt(b.r_rel_deg_per_100m):>14}")
    return "\n".join(lines)


@click.command("metrics")
@click.option("--gt", "gt_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Ground-truth KITTI pose file (12 numbers a line).")
@click.option("--est", "est_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Estimated poses: 12 numbers a line, or a frame index and 12 numbers.")
@click.option("--align", type=click.Choice(ALIGN_MODES), default="none", show_default=True,
              help="Alignment before evaluation (kitti-odom-eval's options).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="Also write the metrics as JSON to this file.")
def metrics(gt_path: Path, est_path: Path, align: str, json_path: Path | None) -> None:
    """KITTI odometry metric (t_rel, r_rel), ATE and 1-frame RPE of EST against GT."""
    if json_path is not None:  # never over a pose file or a file avo-xai did not write; before the evaluation
        check_output_file(json_path, [gt_path, est_path], what="--json", kind="metrics-json")
    result = evaluate_pose_files(gt_path, est_path, align=align)
    click.echo(f"{est_path} against {gt_path}")
    click.echo(render_table(result))
    if json_path is not None:
        payload = {OUTPUT_KEY: "metrics-json", "avo_xai_version": __version__, "gt_file": str(gt_path),
                   "est_file": str(est_path), **result.to_dict()}
        with atomic_file(json_path, kind="metrics-json", what="--json") as fh:
            json.dump(payload, fh, indent=2, allow_nan=False)
            fh.write("\n")
        click.echo(f"wrote {json_path}")
