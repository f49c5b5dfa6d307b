"""``avo-xai consistency``: which semantic categories the models' attributions fall on, over time."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._common import (
    camera_option,
    cluster_options,
    driver_device,
    device_option,
    kitti_root_option,
    models_option,
    open_runner,
    parse_seqs,
    resolve_data,
    split_list,
)
from avo_xai.cli._options import ig_options, method_option
from avo_xai.cli.segment_cmd import segmenter_options


@click.command()
@click.option("--seg-masks", type=click.Path(path_type=Path), default=None,
              help="Folder of label PNGs, one per frame (default on the built-in data: its own masks).")
@click.option("--class-map", type=click.Path(path_type=Path), default=None, help="JSON class map of the masks.")
@click.option("--mask-encoding", type=click.Choice(["auto", "ids", "train_ids", "palette"]), default="auto",
              show_default=True)
@click.option("--resize-masks", is_flag=True,
              help="Accept masks of another aspect ratio than the frames and stretch them (nearest neighbour).")
@click.option("--segmenter", default=None, metavar="MODEL",
              help="Make the masks with this transformers segmentation model (a save_pretrained folder or hub "
                   "name), as avo-xai segment does, instead of --seg-masks.")
@segmenter_options("--segmenter-class-map", "--segmenter-size")
@click.option("--seq", default="07", show_default=True,
              help="Sequence id, a list 03,05 or a range 00-10 (one result folder each; --seg-masks then holds "
                   "a folder per sequence).")
@click.option("--frames", "frame_range", default="100:150", show_default=True,
              help="START:END (END exclusive), or all.")
@models_option
@device_option
@kitti_root_option
@camera_option
@ig_options
@method_option
@cluster_options
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None)
def consistency(seg_masks, class_map, mask_encoding, resize_masks, segmenter, segmenter_class_map, segmenter_size,
                seq, frame_range, models, device, kitti_root, camera, target, baseline, steps, tolerance, max_steps,
                no_cache, method, workers, ray_address, shard_frames, out) -> None:
    """Attribution mass per category and frame, top-category timelines, stability summary."""
    from avo_xai._device import resolve_device
    from avo_xai.cli._options import ig_settings
    from avo_xai.cli._analysis import load_models
    from avo_xai.cli._output import check_result_out
    from avo_xai.errors import AvoXaiError

    dev = resolve_device(device, here=ray_address is None)  # a remote cluster's nodes hold the GPUs

    inputs = (kitti_root, models, seg_masks, class_map, segmenter, segmenter_class_map)
    seqs = parse_seqs(seq)
    if out is not None and len(seqs) == 1:  # before anything runs (the built-in data may need rendering first)
        check_result_out(out, "consistency", *inputs)
    if len(seqs) > 1 and seg_masks is not None:
        missing = [s for s in seqs if not (Path(seg_masks) / s).is_dir()]
        if missing:
            raise AvoXaiError(f"--seq {seq} names several sequences, so --seg-masks {seg_masks} must hold one folder "
                              f"per sequence; {Path(seg_masks) / missing[0]} is missing")
    settings = ig_settings(target=target, baseline=baseline, steps=steps, tolerance=tolerance, max_steps=max_steps)
    source = resolve_data(kitti_root, seqs)
    runner = open_runner(workers, ray_address, dev)
    try:
        loaded = load_models(split_list(models, "--models"), driver_device(runner, dev))
        for seq_id in seqs:
            masks = Path(seg_masks) / seq_id if len(seqs) > 1 and seg_masks is not None else seg_masks
            _consistency_of(seq_id, source, loaded, settings, runner, dev, frame_range, camera, masks, class_map,
                            mask_encoding, resize_masks, segmenter, segmenter_class_map, segmenter_size, method,
                            no_cache, shard_frames, out, len(seqs) > 1, inputs)
    finally:
        runner.close()


def _consistency_of(seq_id, source, loaded, settings, runner, dev, frame_range, camera, seg_masks, class_map,
                    mask_encoding, resize_masks, segmenter, segmenter_class_map, segmenter_size, method, no_cache,
                    shard_frames, out, several, inputs) -> None:
    from avo_xai.analyses.consistency import run_consistency, write_consistency
    from avo_xai.analyses.saliency import run_saliency
    from avo_xai.analyses.segmentation import SegmentationSource
    from avo_xai.attribution.cache import AttributionCache
    from avo_xai.attribution.shards import SHARD_FRAMES
    from avo_xai.cli._analysis import echo_moving_share, open_sequence
    from avo_xai.cli._output import check_result_out

    sequence, frames = open_sequence(source, seq_id, camera, frame_range, settings.target_name)
    name = f"consistency-{seq_id}-{frames.start}-{frames.stop}"
    if out is None or several:
        out = (Path("runs") if out is None else Path(out)) / name
        check_result_out(out, "consistency", *inputs)
    seg_origin = None
    if segmenter is not None:  # masks of frames t-1 and t from the model, cached (see avo-xai segment)
        from avo_xai.cli.segment_cmd import masks_from_segmenter

        seg_masks, seg_origin = masks_from_segmenter(segmenter, segmenter_class_map, segmenter_size, dev, sequence,
                                                     range(frames.start - 1, frames.stop), seg_masks, class_map)
        class_map, mask_encoding = None, "ids"
    segmentation = SegmentationSource.for_sequence(sequence, seg_masks, class_map, mask_encoding,
                                                   resize_masks=resize_masks)
    if seg_origin is not None:
        segmentation.origin = seg_origin
    segmentation.require([frames.start - 1, *frames])
    segmentation.labels(frames.start, (8, 8))  # decode one mask now: unknown labels fail before IG runs
    run = run_saliency(loaded, sequence, frames, settings, cache=None if no_cache else AttributionCache(),
                       data_label=source.label, method=method,
                       labels=segmentation.labels if method == "feature_ablation" else None, runner=runner,
                       shard_frames=shard_frames or SHARD_FRAMES, device=str(dev))
    result = run_consistency(run.results, segmentation, seq_id)
    write_consistency(result, run, out, source, segmentation)
    for note in result.notes:
        click.echo(f"note: {note}")
    click.echo(result.summary().to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    echo_moving_share(out)
    if run.cache_hits:
        click.echo(f"{run.cache_hits} frames came from the attribution cache")
    click.echo(f"wrote {out}/report.html")
