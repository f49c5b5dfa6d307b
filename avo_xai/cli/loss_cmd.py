"""``avo-xai loss``: frame-to-frame loss traces of VO models beside the moving-object area."""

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


@click.command()
@click.option("--seq", required=True, help="Sequence id, e.g. 07.")
@click.option("--frames", "frame_range", default=None, help="START:END (END exclusive).")
@models_option
@device_option
@kitti_root_option
@camera_option
@click.option("--seg-masks", type=click.Path(path_type=Path), default=None,
              help="Masks whose car/person classes give the moving-object area (built-in data: its own).")
@click.option("--class-map", type=click.Path(path_type=Path), default=None, help="JSON class map of the masks.")
@click.option("--mask-encoding", type=click.Choice(["auto", "ids", "train_ids", "palette"]), default="auto",
              show_default=True)
@click.option("--resize-masks", is_flag=True,
              help="Accept masks of another aspect ratio than the frames and stretch them (nearest neighbour).")
@click.option("--backend", type=click.Choice(["torch", "onnxruntime"]), default="onnxruntime", show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None)
def loss(seq, frame_range, models, device, kitti_root, camera, seg_masks, class_map, mask_encoding, resize_masks, backend,
         out) -> None:
    """Per-frame loss, translation and rotation errors; loss.csv, a plot and report.html."""
    from avo_xai.analyses.loss_trace import run_loss_trace, write_loss_trace
    from avo_xai.analyses.segmentation import SegmentationSource
    from avo_xai.cli._analysis import load_models, open_sequence
    from avo_xai.cli._output import check_result_out
    from avo_xai._device import resolve_device
    from avo_xai.models.capabilities import exports_onnx
    from avo_xai.models.onnx_cache import cached_onnx

    dev = resolve_device(device)
    inputs = (kitti_root, models, seg_masks, class_map)
    if out is not None:  # before anything runs (the built-in data may need rendering first)
        check_result_out(out, "loss", *inputs)
    from avo_xai.cli._common import one_seq

    seq_id = one_seq(seq, "loss")
    source = resolve_data(kitti_root, [seq_id])
    sequence, frames = open_sequence(source, seq_id, camera, frame_range)
    if out is None:
        out = Path("runs") / f"loss-{seq_id}-{frames.start}-{frames.stop}"
        check_result_out(out, "loss", *inputs)
    loaded = load_models(split_list(models, "--models"), dev)
    if dev.type != "cpu":
        backend = "torch"  # onnxruntime runs here on the CPU only
    segmentation = None
    if seg_masks is not None or "semantic" in sequence.aux_folders():
        segmentation = SegmentationSource.for_sequence(sequence, seg_masks, class_map, mask_encoding,
                                                       resize_masks=resize_masks)
        segmentation.require(list(frames))
    # models that export an ONNX step run on onnxruntime; the others on torch
    onnx = ({n: cached_onnx(m, c) for n, (m, c) in loaded.items() if exports_onnx(m)}
            if backend == "onnxruntime" else None)
    trace = run_loss_trace(loaded, sequence, frames, backend=backend, onnx_paths=onnx, segmentation=segmentation)
    write_loss_trace(trace, out, source)
    for note in segmentation.notes if segmentation is not None else []:
        click.echo(f"note: {note}")
    click.echo(trace.fluctuation().to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    click.echo(f"wrote {out}/report.html")
