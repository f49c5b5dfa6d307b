"""``avo-xai trust``: can the explanations be trusted? Coverage, memory share, cascading
randomisation, deletion / insertion / ROAD faithfulness and infidelity, with intervals."""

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


#: what switches a check on where --checks names it: the option and its fix
_SWITCHED_ON_BY = {"lags": "needs --lags K, the pairs back to attribute (e.g. --lags 8)",
                   "memory": "is switched off by --no-memory; drop it",
                   "cascading_randomisation": "is switched off by --sanity-frames 0; give 1 or more",
                   "agreement": "is switched off by --agreement-objects 0; give 1 or more"}


def _check_named_checks_run(ts) -> None:
    """A check that ``--checks`` names but the other options leave off is a one-line error naming
    the option that switches it on, never a run that exits 0 with an empty ``trust.csv``."""
    from avo_xai.errors import AvoXaiError
    from avo_xai.trust import registered_checks

    off = [c.name for c in registered_checks() if c.name in (ts.checks or ()) and not c.enabled(ts)]
    if off:
        name = off[0]
        why = _SWITCHED_ON_BY.get(name, "is switched off by the other options")
        raise AvoXaiError(f"--checks {name}: the {name} check {why}")


@click.command()
@click.option("--seq", required=True, help="Sequence id, e.g. 07.")
@click.option("--frames", "frame_range", default=None, help="START:END (END exclusive), e.g. 100:150.")
@models_option
@click.option("--methods", default="ig,saliency,input_x_gradient", show_default=True,
              help="Comma-separated attribution methods to check (see avo-xai saliency --method).")
@device_option
@kitti_root_option
@camera_option
@ig_options
@click.option("--sanity-frames", type=click.IntRange(0, 1000), default=5, show_default=True,
              help="Frames (evenly spaced) of the randomisation cascade; 0 skips it.")
@click.option("--sanity-steps", type=click.IntRange(2, 4096), default=16, show_default=True,
              help="IG steps of the randomised models.")
@click.option("--patch", type=click.IntRange(1, 256), default=16, show_default=True,
              help="Patch size (pixels at the model's input size) of the deletion and insertion curves.")
@click.option("--curve-steps", type=click.IntRange(2, 1000), default=20, show_default=True,
              help="Points of each deletion / insertion curve (besides both ends).")
@click.option("--n-random", type=click.IntRange(1, 100), default=5, show_default=True,
              help="Random orders averaged for the random curve.")
@click.option("--road-every", type=click.IntRange(1, 10000), default=5, show_default=True,
              help="ROAD (noisy linear imputation) curves on every N-th frame; plain ones on all.")
@click.option("--curve-backend", type=click.Choice(["onnxruntime", "torch"]), default="onnxruntime", show_default=True,
              help="What evaluates the perturbed pairs of the faithfulness curves (onnxruntime: on the CPU, for "
                   "models that export their step; the others use torch).")
@click.option("--no-memory", is_flag=True, help="Skip the memory attribution.")
@click.option("--lags", type=click.IntRange(0, 64), default=0, show_default=True, metavar="K",
              help="Memory by frame: attribute the last K pairs of the window and the state before them "
                   "jointly (0: off; 8 is a usual choice).")
@click.option("--agreement-objects", type=click.IntRange(0, 1000), default=5, show_default=True, metavar="N",
              help="Agreement with the interventions: the largest N objects of each pair removed alone (the built-in "
                   "world, or real frames with --seg-masks), each method's mass on them scored against the effect "
                   "(0: off).")
@click.option("--seg-masks", type=click.Path(path_type=Path), default=None,
              help="On real frames: label PNGs, one per frame, whose vehicle and person components are the objects "
                   "of the agreement check (inpainted away) and the classes of feature_ablation.")
@click.option("--class-map", type=click.Path(path_type=Path), default=None, help="JSON class map of the masks.")
@click.option("--checks", default=None, help="Comma-separated trust checks to run (default: all that the options "
              "ask for): coverage, input_dependence, cascading_randomisation, faithfulness, memory, lags, "
              "agreement.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--workers", type=int, default=None, metavar="N",
              help="Check the models in parallel on a local Ray cluster of N worker processes, one task a model "
                   "(pip install 'avo-xai[cluster]').")
@click.option("--ray-address", default=None, metavar="ADDR", help="Run the tasks on the Ray cluster at ADDR.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Result folder (default: runs/trust-SEQ-START-END).")
def trust(seq, frame_range, models, methods, device, kitti_root, camera, target, baseline, steps, tolerance,
          max_steps, no_cache, sanity_frames, sanity_steps, patch, curve_steps, n_random, road_every, no_memory, seed,
          workers, ray_address, out, lags=0, checks=None, curve_backend="onnxruntime", agreement_objects=5,
          seg_masks=None, class_map=None) -> None:
    """Trust checks of each model's explanations: trust.csv, curves and report.html."""
    from avo_xai._device import resolve_device
    from avo_xai.analyses.trust import TrustSettings, run_trust, write_trust
    from avo_xai.cli._options import ig_settings
    from avo_xai.attribution.methods import make_method
    from avo_xai.cli._analysis import builtin_segmentation, load_models, open_sequence
    from avo_xai.cli._output import check_result_out

    dev = resolve_device(device, here=ray_address is None)  # a remote cluster's nodes hold the GPUs
    method_list = split_list(methods, "--methods")
    for m in method_list:
        make_method(m)  # unknown names fail before anything runs
    if out is not None:
        check_result_out(out, "trust", kitti_root, models, seg_masks, class_map)
    from avo_xai.cli._common import one_seq

    seq_id = one_seq(seq, "trust")
    settings = ig_settings(target=target, baseline=baseline, steps=steps, tolerance=tolerance, max_steps=max_steps,
                           seed=seed)
    ts = TrustSettings(methods=tuple(method_list), sanity=sanity_frames > 0, sanity_frames=sanity_frames,
                       sanity_steps=sanity_steps, patch=patch, curve_steps=curve_steps,
                       n_random=n_random, road_every=road_every, memory=not no_memory, seed=seed, lags=lags,
                       checks=tuple(split_list(checks, "--checks")) if checks else None,
                       onnx_curves=curve_backend == "onnxruntime", agreement_objects=agreement_objects)
    from avo_xai.trust import active_checks

    active_checks(ts)  # unknown check names and checks left off fail before any work
    _check_named_checks_run(ts)
    source = resolve_data(kitti_root, [seq_id])
    sequence, frames = open_sequence(source, seq_id, camera, frame_range, target)
    if out is None:
        out = Path("runs") / f"trust-{seq_id}-{frames.start}-{frames.stop}"
        check_result_out(out, "trust", kitti_root, models)
    from avo_xai.cli._common import driver_device, open_runner

    runner = open_runner(workers, ray_address, dev)
    loaded = load_models(split_list(models, "--models"), driver_device(runner, dev))
    labels = None
    if seg_masks is not None:
        from avo_xai.analyses.segmentation import SegmentationSource

        segmentation = SegmentationSource.for_sequence(sequence, seg_masks, class_map)
        segmentation.require(range(frames.start - 1, frames.stop))
        labels = segmentation.labels
    elif "feature_ablation" in method_list:
        segmentation = builtin_segmentation(sequence)
        if segmentation is None:
            from avo_xai.errors import AvoXaiError

            raise AvoXaiError("--methods feature_ablation ablates segmentation classes, and this data has no "
                              "masks; drop it from --methods")
        labels = segmentation.labels
    if agreement_objects and (ts.checks is None or "agreement" in ts.checks) and seg_masks is None \
            and not (sequence.seq_dir / "synthetic.json").is_file():
        if ts.checks is not None:
            from avo_xai.errors import AvoXaiError

            raise AvoXaiError("--checks agreement removes the objects of each pair: on real frames give --seg-masks DIR "
                              "(its vehicle and person components are the objects)")
        click.echo("avo-xai: note: the agreement check is skipped: these frames are not a generated world and no "
                   "--seg-masks names their objects", err=True)
    from avo_xai.attribution.cache import AttributionCache

    cache = None if no_cache else AttributionCache()
    try:
        if runner.kind == "serial":
            result = run_trust(loaded, sequence, frames, settings, ts, labels=labels, cache=cache)
        else:
            from avo_xai.analyses.trust import run_trust_distributed

            result = run_trust_distributed(runner, loaded, sequence, frames, settings, ts, labels=labels,
                                           cache=cache, device=str(dev))
    finally:
        runner.close()
    write_trust(result, out, source)
    table = result.table()
    for (model, method), g in table.groupby(["model", "method"], sort=False):
        parts = []
        for check, metric, label in (("cascading_randomisation", "spearman", "rank corr. at conv1"),
                                     ("deletion", "auc_morf", "deletion AUC morf"),
                                     ("deletion", "auc_random", "random"),
                                     ("memory", "memory_share", "memory share (joint)"),
                                     ("memory", "memory_effect_share", "memory share (by intervention)"),
                                     ("input_dependence", "static_share", "static pair keeps"),
                                     ("input_dependence", "black_share", "black pair keeps"),
                                     ("input_dependence", "reversed_tz_ratio", "reversed tz ratio")):
            v = g[(g["check"] == check) & (g["metric"] == metric)]
            if check == "deletion":
                v = v[v["stage"] == "plain"]
            if len(v):
                parts.append(f"{label} {v['value'].iloc[-1]:.3f}")
        if parts:
            click.echo(f"{model} / {method}: " + ", ".join(parts))
    looks = table[(table["check"] == "input_dependence") & (table["metric"] == "flagged") & (table["value"] == 1.0)]
    for model in looks["model"]:
        click.echo(f"warning: {model} does not look: its static or black pair keeps more than 10% of its real "
                   "translation, so its maps explain a residue (see input_dependence in the report)")
    click.echo(f"wrote {out}/trust.csv and {out}/report.html")
