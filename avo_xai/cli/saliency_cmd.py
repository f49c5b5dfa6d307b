"""``avo-xai saliency``: integrated-gradients overlays of VO models over a frame range."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._options import ig_options, method_option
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


def tolerance_sentence(comp, settings) -> str:
    """What --tolerance achieved on a run's frames, naming the rule that ran: the estimated error
    of the maps (times --tolerance-safety) within it, or where --max-steps stopped the refinement
    first. The estimate is called one: it is not a bound."""
    tol, safety = settings.tolerance, getattr(settings, "tolerance_safety", 1.0)
    nested = settings.resolved_rule in ("nested", "fitted")  # both estimate from their own points
    rule = {"nested": "nested midpoint rule", "fitted": "the model's fitted placement"}.get(
        settings.resolved_rule, "Gauss-Legendre, steps doubled")
    q = comp["quadrature_error"]
    met = safety * q <= tol  # an error that was not estimated (NaN) is not within it
    if not nested:  # Gauss-Legendre's doubling also waits for completeness
        met &= comp["completeness"] <= tol
    worst = q.max() if q.notna().any() else float("nan")
    evals = f", {comp['gradient_evaluations'].mean():.1f} gradient evaluations a frame"
    times = f" x {safety:g} (--tolerance-safety)" if safety != 1.0 else ""
    if met.all():
        what = "estimated error of the maps" + (" (completeness too)" if not nested else "")
        return (f"--tolerance {tol:g}: the {what}{times} was within it on every frame ({rule}; worst estimate "
                f"{worst:.2g}{evals}); an estimate, not a bound"
                + ("" if safety != 1.0 else " (--tolerance-safety F adds margin)"))
    unestimated = int(q.isna().sum())
    why = (f"; the error could not be estimated on {unestimated} (--max-steps {settings.max_steps} leaves no room for "
           "a second level of the nested rule, 12 points)" if unestimated and nested else "")
    return (f"warning: --tolerance {tol:g} was NOT reached on {int((~met).sum())} of {len(comp)} frames: --max-steps "
            f"{settings.max_steps} stopped the refinement first ({rule}; worst estimated error {worst:.2g}"
            f"{f', {safety:g}x that compared' if safety != 1.0 else ''}{evals}){why}; raise --max-steps or the "
            "tolerance")


@click.command()
@click.option("--seq", required=True, help="Sequence id, a list 03,05 or a range 00-10 (one result folder each).")
@click.option("--frames", "frame_range", default=None,
              help="START:END (END exclusive), e.g. 100:150, or all (the default).")
@models_option
@device_option
@kitti_root_option
@camera_option
@ig_options
@method_option
@cluster_options
@click.option("--trust", "with_trust", is_flag=True,
              help="Also run the trust checks (avo-xai trust) and link them from the report.")
@click.option("--map", "which", type=click.Choice(["combined", "prev", "cur", "signed"]), default="combined",
              show_default=True, help="Magnitude of both frames, of one, or signed (red: more of the target, "
                                      "blue: less).")
@click.option("--animation", type=click.Choice(["gif", "mp4"]), default="gif", show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Result folder (default: runs/saliency-SEQ-START-END); with several sequences, the folder "
                   "that holds one result folder per sequence.")
def saliency(seq, frame_range, models, device, kitti_root, camera, target, baseline, steps, tolerance, max_steps,
             no_cache, method, workers, ray_address, shard_frames, with_trust, which, animation, out) -> None:
    """Which pixels of both input frames drive each model's pose estimate."""
    from avo_xai._device import resolve_device
    from avo_xai.cli._options import ig_settings
    from avo_xai.cli._analysis import load_models
    from avo_xai.cli._output import check_result_out

    dev = resolve_device(device, here=ray_address is None)  # a remote cluster's nodes hold the GPUs
    seqs = parse_seqs(seq)
    if out is not None and len(seqs) == 1:  # before anything runs (the built-in data may need rendering first)
        check_result_out(out, "saliency", kitti_root, models)
    settings = ig_settings(target=target, baseline=baseline, steps=steps, tolerance=tolerance, max_steps=max_steps)
    source = resolve_data(kitti_root, seqs)
    runner = open_runner(workers, ray_address, dev)
    try:
        loaded = load_models(split_list(models, "--models"), driver_device(runner, dev))
        for seq_id in seqs:
            _saliency_of(seq_id, source, loaded, settings, runner, dev, frame_range, camera, models, kitti_root,
                         no_cache, method, shard_frames, with_trust, which, animation, out, len(seqs) > 1)
    finally:
        runner.close()


def _saliency_of(seq_id, source, loaded, settings, runner, dev, frame_range, camera, models, kitti_root, no_cache,
                 method, shard_frames, with_trust, which, animation, out, several) -> None:
    from avo_xai.analyses.saliency import run_saliency, write_saliency
    from avo_xai.attribution.cache import AttributionCache
    from avo_xai.attribution.shards import SHARD_FRAMES
    from avo_xai.cli._analysis import builtin_segmentation, echo_moving_share, open_sequence
    from avo_xai.cli._output import check_result_out
    from avo_xai.errors import AvoXaiError

    sequence, frames = open_sequence(source, seq_id, camera, frame_range, settings.target_name)
    name = f"saliency-{seq_id}-{frames.start}-{frames.stop}"
    if out is None or several:
        out = (Path("runs") if out is None else Path(out)) / name if several or out is None else out
        check_result_out(out, "saliency", kitti_root, models)
    segmentation = builtin_segmentation(sequence)
    labels = None
    if method == "feature_ablation":
        if segmentation is None:
            raise AvoXaiError("--method feature_ablation ablates segmentation classes, and this data has no masks; "
                              "use avo-xai consistency --seg-masks DIR --method feature_ablation")
        labels = segmentation.labels
    run = run_saliency(loaded, sequence, frames, settings, cache=None if no_cache else AttributionCache(),
                       data_label=source.label, method=method, labels=labels, runner=runner,
                       shard_frames=shard_frames or SHARD_FRAMES, device=str(dev))
    trust = None
    if with_trust:
        from avo_xai.analyses.trust import TrustSettings, run_trust

        methods = tuple(dict.fromkeys((method, "saliency", "input_x_gradient")))
        trust = run_trust(loaded, sequence, frames, settings, TrustSettings(methods=methods), labels=labels)
    write_saliency(run, out, source, animation=animation, which=which, segmentation=segmentation, trust=trust)
    echo_moving_share(out)
    for name, res in run.results.items():
        comp = res.completeness_table()
        c, cover = comp["completeness"], comp["covered_share"]
        quality = f", completeness median {c.median():.3f}, max {c.max():.3f}" if res.method == "ig" else ""
        evals = comp["gradient_evaluations"]
        if (evals > 0).any():
            quality += f", {evals.mean():.1f} gradient evaluations a frame"
        computed = sum(len(s["computed"]) for s in run.shards if s["model"] == name)
        click.echo(f"{name}: {len(res.frames)} frames by {res.method} ({computed} computed) in "
                   f"{run.seconds[name]:.1f} s ({run.seconds[name] / len(res.frames):.2f} s/frame){quality}; "
                   + (f"F(x) - F(baseline) covers {100 * cover.median():.0f}% of F(x) (median)" if cover.notna().any()
                      else "F(x) is 0 on every frame, so the share of it the maps explain is undefined"))
        if settings.tolerance is not None and res.method == "ig":
            click.echo(tolerance_sentence(comp, settings))
    if runner.kind != "serial":
        click.echo(f"{len(run.shards)} shards on {runner.workers} Ray workers in {run.wall_seconds:.1f} s "
                   f"({len(frames) * len(run.models) / max(run.wall_seconds, 1e-9):.2f} frames/s)")
    if run.cache_hits:
        click.echo(f"{run.cache_hits} frames came from the attribution cache")
    click.echo(f"wrote {out}/report.html")
