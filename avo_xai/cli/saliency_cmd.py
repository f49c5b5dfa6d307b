"""``avo-xai saliency``: integrated-gradients overlays of VO models over a frame range."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._common import (
    device_option,
    kitti_root_option,
    models_option,
    parse_seqs,
    resolve_data,
    split_list,
)


def ig_options(fn):
    """Options shared by every command that attributes (saliency, consistency)."""
    from avo_xai.attribution.baselines import BASELINES
    from avo_xai.attribution.targets import TARGETS

    for opt in reversed([
        click.option("--target", type=click.Choice(TARGETS), default="trans_norm", show_default=True,
                     help="What IG explains: an se(3) component, a norm, or the frame loss."),
        click.option("--baseline", type=click.Choice(BASELINES), default="black", show_default=True),
        click.option("--steps", type=click.IntRange(2, 4096), default=50, show_default=True,
                     help="Integration steps (Gauss-Legendre)."),
        click.option("--tolerance", type=click.FloatRange(0, 1), default=None,
                     help="Double the steps until completeness is at most this (max --max-steps)."),
        click.option("--max-steps", type=click.IntRange(2, 8192), default=400, show_default=True),
        click.option("--no-cache", is_flag=True, help="Recompute even if cached attributions exist."),
    ]):
        fn = opt(fn)
    return fn


@click.command()
@click.option("--seq", required=True, help="Sequence id, e.g. 07.")
@click.option("--frames", "frame_range", default=None, help="START:END (END exclusive), e.g. 100:150.")
@models_option
@device_option
@kitti_root_option
@click.option("--camera", default=None, help="Camera folder (default: image_2 if present, else image_0).")
@ig_options
@click.option("--animation", type=click.Choice(["gif", "mp4"]), default="gif", show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Result folder (default: runs/saliency-SEQ-START-END).")
def saliency(seq, frame_range, models, device, kitti_root, camera, target, baseline, steps, tolerance, max_steps,
             no_cache, animation, out) -> None:
    """Which pixels of both input frames drive each model's pose estimate."""
    from avo_xai._device import resolve_device
    from avo_xai.analyses.saliency import run_saliency, write_saliency
    from avo_xai.attribution.cache import AttributionCache
    from avo_xai.attribution.engine import IGSettings
    from avo_xai.cli._analysis import (
        builtin_segmentation,
        echo_moving_share,
        load_models,
        open_sequence,
    )
    from avo_xai.cli._output import check_result_out

    dev = resolve_device(device)
    if out is not None:  # before anything runs (the built-in data may need rendering first)
        check_result_out(out, "saliency", kitti_root, models)
    (seq_id,) = parse_seqs(seq)[:1]
    source = resolve_data(kitti_root, [seq_id])
    sequence, frames = open_sequence(source, seq_id, camera, frame_range, target)
    if out is None:
        out = Path("runs") / f"saliency-{seq_id}-{frames.start}-{frames.stop}"
        check_result_out(out, "saliency", kitti_root, models)
    loaded = load_models(split_list(models, "--models"), dev)
    settings = IGSettings(target=target, baseline=baseline, steps=steps, tolerance=tolerance, max_steps=max_steps)
    segmentation = builtin_segmentation(sequence)
    run = run_saliency(loaded, sequence, frames, settings, cache=None if no_cache else AttributionCache(),
                       data_label=source.label)
    write_saliency(run, out, source, animation=animation, segmentation=segmentation)
    echo_moving_share(out)
    for name, res in run.results.items():
        c = [f.completeness for f in res.frames]
        click.echo(f"{name}: {len(res.frames)} frames in {run.seconds[name]:.1f} s "
                   f"({run.seconds[name] / len(res.frames):.2f} s/frame), completeness median "
                   f"{sorted(c)[len(c) // 2]:.3f}, max {max(c):.3f}")
    if run.cache_hits:
        click.echo(f"{run.cache_hits} frames came from the attribution cache")
    click.echo(f"wrote {out}/report.html")
