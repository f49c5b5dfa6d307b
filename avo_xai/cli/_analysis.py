"""Shared steps of the analysis commands: models, sequence and frame range, moving objects."""

from __future__ import annotations

from avo_xai.errors import AvoXaiError


def load_models(specs: list[str], device=None) -> dict:
    """name -> (model, checkpoint or card) for every ``--models`` entry, on ``device``."""
    from avo_xai.models.registry import distinct_names, load_model

    models = [(spec, *load_model(spec, device or "cpu")) for spec in specs]
    # models of the same name from different folders are told apart by their folders
    names = distinct_names([(spec, ckpt) for spec, _, ckpt in models])
    return {name: (model, ckpt) for name, (_, model, ckpt) in zip(names, models)}


def open_sequence(source, seq: str, camera: str | None, frame_range: str | None, target: str | None = None):
    """The sequence and a validated frame range (frames need a predecessor: the range starts at 1)."""
    from avo_xai.data.kitti import KittiOdometry

    sequence = KittiOdometry(source.root).sequence(seq, camera=camera)
    if frame_range is not None and frame_range.strip().lower() == "all":
        frame_range = None
    frames = sequence.frames(frame_range)
    if frames.start == 0:
        if len(frames) < 2:
            raise AvoXaiError(f"frames {frame_range}: frame 0 has no previous frame; start at 1 or later")
        frames = range(1, frames.stop)
        if frame_range is not None:  # the user asked for frame 0: say what runs instead
            import click

            click.echo(f"avo-xai: note: --frames {frame_range.strip()}: frame 0 has no previous frame; "
                       f"running frames {frames.start}:{frames.stop}", err=True)
    if target == "loss" and not sequence.has_ground_truth:
        raise AvoXaiError(f"--target loss needs ground truth: {sequence.ground_truth_note}; choose another target")
    return sequence, frames


def builtin_segmentation(sequence):
    """The built-in data's own masks (semantics, ground-truth motion), or None on other data."""
    if "semantic" not in sequence.aux_folders():
        return None
    from avo_xai.analyses.segmentation import SegmentationSource

    return SegmentationSource.for_sequence(sequence)


def echo_moving_share(folder) -> None:
    import click
    import pandas as pd

    path = folder / "moving_share_summary.csv"
    if not path.is_file():
        click.echo("moving-object share: no moving-object masks for this data")
        return
    from avo_xai.stats.bootstrap import row_note

    for _, r in pd.read_csv(path).iterrows():
        if pd.notna(r.get("ci_low")) and pd.notna(r.get("ci_high")):
            ci = f" [95 % CI {r['ci_low']:.2f}, {r['ci_high']:.2f}]"
        else:  # no interval: why, where the folder has interval columns at all
            ci = f" ({row_note(r)})" if "ci_low" in r else ""
        click.echo(f"{r['model']}: attribution on moving objects {100 * r['mean_share']:.1f}% against "
                   f"{100 * r['mean_area']:.1f}% of the area (ratio {r['share_to_area_ratio']:.2f}{ci}, "
                   f"{int(r['frames_with_moving_objects'])} frames with moving objects)")
    diffs = folder / "moving_share_differences.csv"
    if diffs.is_file():
        from avo_xai.report.sections import difference_sentence

        for _, r in pd.read_csv(diffs).drop(columns="statistic", errors="ignore").iterrows():
            click.echo(f"ratio {difference_sentence(r)}")
