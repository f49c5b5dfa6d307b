"""``avo-xai scenarios``: the paper's attribution figure: frames of six kinds (saturation,
turning, straight driving, three with moving objects) found in a sequence, attributed by each
model, as one 300 dpi sheet and a report."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._common import (
    camera_option,
    device_option,
    kitti_root_option,
    models_option,
    resolve_data,
    split_list,
)
from avo_xai.cli._options import ig_options


@click.command()
@click.option("--seq", required=True, help="Sequence id, e.g. 07.")
@click.option("--frames", "frame_range", default=None,
              help="START:END (END exclusive) to look for scenarios in (default: the whole sequence).")
@models_option
@device_option
@kitti_root_option
@camera_option
@click.option("--seg-masks", type=click.Path(path_type=Path), default=None,
              help="Label PNGs, one per frame, whose vehicle and person classes mark moving objects (default on "
                   "the built-in data: its ground-truth moving-object masks; without either, the three moving-"
                   "object scenarios are reported missing).")
@click.option("--class-map", type=click.Path(path_type=Path), default=None, help="JSON class map of the masks.")
@click.option("--min-gap", type=click.IntRange(1), default=20, show_default=True,
              help="Frames between any two scenario frames at least.")
@ig_options
@click.option("--map", "which", type=click.Choice(["combined", "prev", "cur", "signed"]), default="combined",
              show_default=True, help="Magnitude of both frames, of one, or signed (red more, blue less).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Result folder (default: runs/scenarios-SEQ).")
def scenarios(seq, frame_range, models, device, kitti_root, camera, seg_masks, class_map, min_gap, target, baseline,
              steps, tolerance, max_steps, no_cache, which, out) -> None:
    """Find the paper's six scenarios in a sequence and draw each model's attribution of them."""
    from avo_xai._device import resolve_device
    from avo_xai.analyses.scenarios import find_scenarios, run_scenarios, write_scenarios
    from avo_xai.attribution.cache import AttributionCache
    from avo_xai.cli._options import ig_settings
    from avo_xai.cli._analysis import builtin_segmentation, load_models, open_sequence
    from avo_xai.cli._output import check_result_out

    dev = resolve_device(device)
    inputs = (kitti_root, models, seg_masks, class_map)
    if out is not None:  # before anything runs (the built-in data may need rendering first)
        check_result_out(out, "scenarios", *inputs)
    from avo_xai.cli._common import one_seq

    seq_id = one_seq(seq, "scenarios")
    settings = ig_settings(target=target, baseline=baseline, steps=steps, tolerance=tolerance, max_steps=max_steps)
    source = resolve_data(kitti_root, [seq_id])
    sequence, frames = open_sequence(source, seq_id, camera, frame_range, target)
    if out is None:
        out = Path("runs") / f"scenarios-{seq_id}"
        check_result_out(out, "scenarios", *inputs)
    if seg_masks is not None:
        from avo_xai.analyses.segmentation import SegmentationSource

        segmentation = SegmentationSource.for_sequence(sequence, seg_masks, class_map)
        segmentation.require(frames)
    else:
        segmentation = builtin_segmentation(sequence)
    found = find_scenarios(sequence, frames, moving=segmentation, min_gap=min_gap, progress=True)
    for s in found:
        where = f"frame {s.frame}" if s.found else "not found"
        click.echo(f"{s.title}: {where} ({s.reason})")
    loaded = load_models(split_list(models, "--models"), dev)
    run = run_scenarios(loaded, sequence, found, settings, cache=None if no_cache else AttributionCache(),
                        data_label=source.label, frames=frames, min_gap=min_gap)
    write_scenarios(run, out, source, which=which)
    for banner in run.banners.values():
        click.echo(f"avo-xai: note: {banner}", err=True)
    if run.cache_hits:
        click.echo(f"{run.cache_hits} frames came from the attribution cache")
    click.echo(f"wrote {out}/scenarios.png and {out}/report.html")
