"""``avo-xai segment``: Cityscapes label-id masks of a frame range from a Hugging Face
segmentation model, for ``consistency --seg-masks`` (or let ``consistency --segmenter`` do both)."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._common import camera_option, device_option, kitti_root_option, resolve_data


def parse_size(ctx, param, value):
    """``HxW`` -> (H, W), or None; a segmenter's input is at least 32 and at most 4096 pixels a side."""
    if value is None:
        return None
    from avo_xai.cli.synth_cmd import parse_size as parse_hw
    from avo_xai.errors import AvoXaiError

    try:
        return parse_hw(value, param.opts[0] if param is not None else "--input-size", low=32, high=(4096, 4096))
    except AvoXaiError as err:
        raise click.BadParameter(str(err)) from None


def segmenter_options(class_map_name: str = "--class-map", size_name: str = "--input-size"):
    """The class-map and input-size options of a segmenter (segment; consistency names them
    --segmenter-class-map and --segmenter-size, its --class-map being that of the masks)."""
    def wrap(fn):
        fn = click.option(size_name, "segmenter_size", default=None, metavar="HxW", callback=parse_size,
                          help="Resize the frames to HxW for the segmenter (default: its image processor's "
                               "size).")(fn)
        return click.option(class_map_name, "segmenter_class_map", default=None, metavar="FILE",
                            help="Map the segmenter's class names to Cityscapes: a JSON object {model name: "
                                 "Cityscapes name or label id}, or cityscapes-train-ids / cityscapes-ids for "
                                 "unnamed classes.")(fn)
    return wrap


@click.command()
@click.option("--seq", required=True, help="Sequence id, e.g. 06.")
@click.option("--frames", "frame_range", default=None, help="START:END (END exclusive); default: all frames.")
@kitti_root_option
@camera_option
@click.option("--segmenter", required=True, metavar="MODEL",
              help="A transformers semantic-segmentation model: the folder save_pretrained wrote, or a hub name "
                   "where the network allows.")
@segmenter_options()
@device_option
@click.option("--batch", type=click.IntRange(1, 256), default=4, show_default=True, help="Frames per forward pass.")
@click.option("--no-preview", is_flag=True, help="Skip the colour previews.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Masks folder (default: runs/segment-SEQ-START-END).")
def segment(seq, frame_range, kitti_root, camera, segmenter, segmenter_class_map, segmenter_size, device, batch,
            no_preview, out) -> None:
    """Semantic masks (Cityscapes label ids, one PNG per frame) and colour previews."""
    from avo_xai._device import resolve_device
    from avo_xai.cli._output import check_result_out
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.models.segmenter import MANIFEST_KIND, HFSegmenter, write_masks

    dev = resolve_device(device)
    inputs = (kitti_root, None, segmenter, segmenter_class_map)
    if out is not None:
        check_result_out(out, MANIFEST_KIND, *inputs)
    from avo_xai.cli._common import one_seq

    seq_id = one_seq(seq, "segment")
    source = resolve_data(kitti_root, [seq_id])
    sequence = KittiOdometry(source.root).sequence(seq_id, camera=camera)
    frames = sequence.frames(frame_range)
    if out is None:
        out = Path("runs") / f"segment-{seq_id}-{frames.start}-{frames.stop}"
        check_result_out(out, MANIFEST_KIND, *inputs)
    model = HFSegmenter.from_pretrained(segmenter, device=dev, class_map=segmenter_class_map, size=segmenter_size)
    write_masks(sequence, frames, model, out, batch=batch, previews=not no_preview,
                extra={"data_label": source.label})
    from avo_xai.results import read_manifest

    manifest = read_manifest(out)
    shares = sorted(manifest["pixel_share"].items(), key=lambda kv: -kv[1])
    click.echo(f"segmented {len(frames)} frames of sequence {seq_id} in {manifest['seconds']:.1f} s "
               f"({manifest['seconds_per_frame']:.3f} s/frame on {dev})")
    click.echo("pixels: " + ", ".join(f"{name} {100 * v:.1f}%" for name, v in shares[:8]))
    click.echo(f"wrote {len(frames)} masks (Cityscapes label ids) to {out}; use them with "
               f"avo-xai consistency --seg-masks {out} --mask-encoding ids")


def masks_from_segmenter(segmenter: str, class_map: str | None, size, device, sequence, frames,
                         seg_masks=None, mask_class_map=None) -> tuple[Path, str]:
    """For ``consistency --segmenter``: the masks of ``frames`` segmented by the model into
    avo-xai's cache (reused while model and frames are unchanged), and where they came from."""
    from avo_xai.models.segmenter import HFSegmenter, cached_masks
    from avo_xai.errors import AvoXaiError

    if seg_masks is not None or mask_class_map is not None:
        raise AvoXaiError("--segmenter makes the masks, so --seg-masks and --class-map do not apply; give the "
                          "segmenter's class map as --segmenter-class-map, or drop --segmenter")
    model = HFSegmenter.from_pretrained(segmenter, device=device, class_map=class_map, size=size,
                                        class_map_option="--segmenter-class-map")
    folder, reused = cached_masks(sequence, frames, model)
    click.echo(f"avo-xai: masks of frames {frames.start}:{frames.stop} by {model.source} "
               f"{'reused from' if reused else 'written to'} {folder}", err=True)
    return folder, f"masks segmented by {model.source} (Cityscapes label ids, cached in {folder})"
