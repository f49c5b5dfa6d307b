"""``avo-xai counterfactual``: the same drive with some objects removed or frozen, and how far each
model's estimate and error move: the causal question a saliency map cannot answer."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._common import (camera_option, device_option, kitti_root_option, models_option, one_seq,
                                 resolve_data, split_list)
from avo_xai.cli._options import ig_options
from avo_xai.errors import AvoXaiError
from avo_xai.cli.segment_cmd import segmenter_options


@click.command()
@click.option("--seq", default="07", show_default=True, help="Sequence id, e.g. 07.")
@click.option("--frames", "frame_range", default="100:150", show_default=True,
              help="START:END (END exclusive), or all.")
@click.option("--edit", "edits", multiple=True, required=True, metavar="EDIT",
              help="remove-moving (every independently moving object), freeze-moving (each stays where it was in "
                   "frame t-1: the pair shows a rigid world) or remove-class:NAME[,NAME] (Cityscapes classes, e.g. "
                   "remove-class:car removes parked cars too); repeat for several edits.")
@click.option("--context", type=click.Choice(["original", "edited"]), default="original", show_default=True,
              help="original: the pair edited, the recurrent state of the original sequence (the pair's effect "
                   "alone); edited: every frame from the sequence start edited and the context re-run.")
@click.option("--max-objects", type=click.IntRange(1, 1000), default=5, show_default=True,
              help="With --edit remove-each-object: the largest N objects of each pair.")
@click.option("--agreement", "agreement", default=None, metavar="METHODS",
              help="With --edit remove-each-object: attribute each original pair with these methods (the --methods "
                   "names, comma-separated) and score each method's mass on every object against its effect.")
@click.option("--maps", is_flag=True, help="Attribute the edited pairs too and follow the attribution mass of the "
                                           "removed objects' pixels.")
@models_option
@device_option
@kitti_root_option
@camera_option
@click.option("--seg-masks", type=click.Path(path_type=Path), default=None,
              help="On real frames: label PNGs, one per frame, of what to remove (the removed pixels are inpainted; "
                   "the built-in world is re-rendered and needs none).")
@click.option("--class-map", type=click.Path(path_type=Path), default=None, help="JSON class map of the masks.")
@click.option("--mask-encoding", type=click.Choice(["auto", "ids", "train_ids", "palette"]), default="auto",
              show_default=True)
@click.option("--segmenter", default=None, metavar="MODEL",
              help="Make the masks with this transformers segmentation model, as avo-xai segment does.")
@segmenter_options("--segmenter-class-map", "--segmenter-size")
@ig_options
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the bootstrap intervals.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Result folder (default: runs/counterfactual-SEQ-A-B).")
def counterfactual(seq, frame_range, edits, context, max_objects, agreement, maps, models, device, kitti_root, camera, seg_masks, class_map,
                   mask_encoding, segmenter, segmenter_class_map, segmenter_size, target, baseline, steps, tolerance,
                   max_steps, no_cache, seed, out) -> None:
    """Re-run each pair with objects removed or frozen and measure the change of estimate and error."""
    from avo_xai._device import resolve_device
    from avo_xai.analyses.counterfactual import run_counterfactual, write_counterfactual
    from avo_xai.analyses.interventions import intervention_for
    from avo_xai.attribution.cache import AttributionCache
    from avo_xai.cli._options import ig_settings
    from avo_xai.cli._analysis import builtin_segmentation, load_models, open_sequence
    from avo_xai.cli._output import check_result_out
    from avo_xai.data.synthetic.edits import parse_edit

    from avo_xai.data.synthetic.edits import EACH_OBJECT

    each_object = any(e.strip() == EACH_OBJECT for e in edits)
    if each_object and (len(edits) > 1 or context != "original" or maps):
        raise AvoXaiError(f"--edit {EACH_OBJECT} runs alone, with --context original (each object removed from the "
                          "pair, the state of the original sequence) and without --maps (use --agreement METHODS)")
    if agreement is not None and not each_object:
        raise AvoXaiError(f"--agreement scores the maps against each object's effect: give --edit {EACH_OBJECT}")
    methods = _methods(agreement) if agreement is not None else []
    parsed = [] if each_object else [parse_edit(e) for e in edits]  # a bad edit fails before any data is read
    dev = resolve_device(device)
    inputs = (kitti_root, models, seg_masks, class_map, segmenter, segmenter_class_map)
    if out is not None:
        check_result_out(out, "counterfactual", *inputs)
    seq_id = one_seq(seq, "counterfactual")
    source = resolve_data(kitti_root, [seq_id])
    sequence, frames = open_sequence(source, seq_id, camera, frame_range, target if maps else None)
    if out is None:
        out = Path("runs") / f"counterfactual-{seq_id}-{frames.start}-{frames.stop}"
        check_result_out(out, "counterfactual", *inputs)
    segmentation = builtin_segmentation(sequence)
    if segmenter is not None or seg_masks is not None:
        from avo_xai.analyses.segmentation import SegmentationSource

        seg_origin = None
        if segmenter is not None:
            from avo_xai.cli.segment_cmd import masks_from_segmenter

            seg_masks, seg_origin = masks_from_segmenter(segmenter, segmenter_class_map, segmenter_size, dev, sequence,
                                                         range(frames.start - 1, frames.stop), seg_masks, class_map)
            class_map, mask_encoding = None, "ids"
        segmentation = SegmentationSource.for_sequence(sequence, seg_masks, class_map, mask_encoding)
        if seg_origin is not None:
            segmentation.origin = seg_origin
        frames_needed = range(0 if context == "edited" else frames.start - 1, frames.stop)
        segmentation.require(frames_needed)
    if each_object:
        _each_object(sequence, frames, source, segmentation, models, dev, target, baseline, steps, tolerance,
                     max_steps, methods, max_objects, no_cache, seed, out)
        return
    interventions = [intervention_for(sequence, e, segmentation) for e in parsed]
    loaded = load_models(split_list(models, "--models"), dev)
    settings = ig_settings(target=target, baseline=baseline, steps=steps, tolerance=tolerance,
                           max_steps=max_steps) if maps else None
    run = run_counterfactual(loaded, sequence, frames, interventions, context=context,
                             moving=segmentation.moving if segmentation is not None else None, settings=settings,
                             maps=maps, cache=None if no_cache else AttributionCache(), data_label=source.label,
                             moving_origin=segmentation.moving_origin if segmentation is not None else "", seed=seed)
    write_counterfactual(run, out, source)
    for iv in interventions:
        if not iv.exact:
            click.echo(f"avo-xai: note: {iv.name}: {iv.method}", err=True)
    _echo_summary(run)
    click.echo(f"wrote {out}/effects.csv and {out}/report.html")


def _methods(text: str) -> list[str]:
    from avo_xai.attribution.methods import METHODS

    names = split_list(text, "--agreement")
    unknown = [n for n in names if n not in METHODS]
    if unknown or not names:
        raise AvoXaiError(f"--agreement {text}: {', '.join(unknown) or 'no method'} is not a method; give some of "
                          f"{', '.join(METHODS)}")
    return list(dict.fromkeys(names))


def _each_object(sequence, frames, source, segmentation, models, dev, target, baseline, steps, tolerance, max_steps,
                 methods, max_objects, no_cache, seed, out) -> None:
    """``--edit remove-each-object``: every object of every pair removed alone, and with
    ``--agreement`` each method's mass on it against its effect."""
    from avo_xai.analyses.counterfactual import write_object_counterfactual
    from avo_xai.analyses.object_effects import InpaintedObjects, RenderedObjects, run_object_effects
    from avo_xai.attribution.cache import AttributionCache
    from avo_xai.cli._analysis import load_models
    from avo_xai.cli._options import ig_settings

    if (sequence.seq_dir / "synthetic.json").is_file():
        objects = RenderedObjects(sequence, cache=not no_cache)
    elif segmentation is None:
        raise AvoXaiError("--edit remove-each-object on real frames needs masks of the objects: give --seg-masks DIR "
                          "(one label PNG per frame) or --segmenter NAME; its vehicle and person components are the "
                          "objects")
    else:
        segmentation.require(range(frames.start - 1, frames.stop))
        objects = InpaintedObjects(sequence, segmentation)
    loaded = load_models(split_list(models, "--models"), dev)
    settings = ig_settings(target=target, baseline=baseline, steps=steps, tolerance=tolerance, max_steps=max_steps)
    run = run_object_effects(loaded, objects, frames, settings, methods=methods, max_objects=max_objects,
                             cache=None if no_cache else AttributionCache(), data_label=source.label, seed=seed)
    write_object_counterfactual(run, out, source, sequence, frames, {n: c for n, (_, c) in loaded.items()},
                                settings=settings, seed=seed, data_label=source.label)
    if not objects.exact:
        click.echo(f"avo-xai: note: remove-each-object: {objects.method}", err=True)
    if run.frames_without_objects:
        empty = run.frames_without_objects
        shown = ", ".join(map(str, empty[:20])) + (", ..." if len(empty) > 20 else "")
        click.echo(f"remove-each-object: the pairs ending at frames {shown} ({len(empty)} of {len(frames)}) have no "
                   "object to remove; they have no rows")
    n = run.effects.groupby("model").size().to_dict() if len(run.effects) else {}
    click.echo(f"remove-each-object: {max(n.values(), default=0)} objects removed one at a time over "
               f"{len(frames) - len(run.frames_without_objects)} pairs")
    for r in run.agreement.sort_values(["model", "spearman"], ascending=[True, False]).itertuples():
        ci = (f" [95 % CI {r.spearman_lo:.2f}, {r.spearman_hi:.2f}]" if r.spearman_lo == r.spearman_lo
              else " (too few frames for an interval)")
        flag = "  (flagged: the interval holds 0)" if r.flagged else ""
        click.echo(f"{r.model}, {r.method}: spearman(|mass|, |effect|) {r.spearman:.2f}{ci}, top object "
                   f"{100 * r.top_share:.0f} % of frames (chance {100 * r.chance_share:.0f} %){flag}")
    click.echo(f"wrote {out}/effects.csv" + (f", {out}/agreement.csv" if len(run.agreement) else "")
               + f" and {out}/report.html")


def _echo_summary(run) -> None:
    from avo_xai.report.folder import difference_sentence
    from avo_xai.stats.bootstrap import describe_bounds, row_note

    summary = run.summary()
    for (edit, model), g in summary.groupby(["edit", "model"], sort=False):
        s = g.set_index("statistic")

        shown = ["delta_trans_m"]

        def iv(name: str, unit: str) -> str:  # the mean, with its interval where it has one
            r = s.loc[name]
            return describe_bounds(r["estimate"], r["ci_low"], r["ci_high"], unit=unit) if not row_note(r) \
                else f"{r['estimate']:.3g}{unit}"

        line = f"{edit}, {model}: the estimate moves {iv('delta_trans_m', ' m')} a frame"
        if s.loc["trans_error_change_m", "estimate"] == s.loc["trans_error_change_m", "estimate"]:
            line += f", its translation error changes by {iv('trans_error_change_m', ' m')}"
            shown.append("trans_error_change_m")
        notes = sorted({row_note(s.loc[name]) for name in shown} - {""})
        click.echo(line + (f" ({'; '.join(notes)})" if notes else ""))
    diffs = run.differences()
    if len(diffs):
        for _, r in diffs[diffs["statistic"].isin(["delta_trans_m", "trans_error_change_m"])].iterrows():
            click.echo(f"{r['edit']}: {difference_sentence(r)}")
