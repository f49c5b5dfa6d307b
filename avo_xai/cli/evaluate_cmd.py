"""``avo-xai evaluate``: run models over sequences; trajectories, KITTI metrics, Table 1, report."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._common import (
    camera_option,
    device_option,
    kitti_root_option,
    models_option,
    parse_seqs,
    resolve_data,
    split_list,
)


@click.command()
@click.option("--seq", "seqs", required=True, help="Sequence ids: 07, 03,05,07 or 03-07.")
@models_option
@device_option
@kitti_root_option
@camera_option
@click.option("--backend", type=click.Choice(["torch", "onnxruntime"]), default="onnxruntime", show_default=True)
@click.option("--mirror", is_flag=True,
              help="Also evaluate every sequence mirrored left-right (frames and poses), as <seq>-mirrored: "
                   "a second drive of the same difficulty, to see how much one sequence's t_rel is chance.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path))
def evaluate(seqs, models, device, kitti_root, camera, backend, mirror, out) -> None:
    """Trajectories as KITTI pose files, metrics.json, a Table-1 comparison and report.html."""
    from avo_xai.cli._output import check_result_out
    from avo_xai.analyses.evaluation import write_evaluation
    from avo_xai.evaluation.evaluate import evaluate_models
    from avo_xai._device import resolve_device
    from avo_xai.cli._analysis import load_models
    from avo_xai.models.capabilities import exports_onnx
    from avo_xai.models.onnx_cache import cached_onnx

    dev = resolve_device(device)
    check_result_out(out, "evaluate", kitti_root, models)  # before anything runs
    seq_ids = parse_seqs(seqs)
    loaded = load_models(split_list(models, "--models"), dev)
    source = resolve_data(kitti_root, seq_ids)
    if dev.type != "cpu":
        backend = "torch"  # onnxruntime runs here on the CPU only
    # models that export an ONNX step run on onnxruntime; the others on torch
    onnx = ({n: cached_onnx(m, c) for n, (m, c) in loaded.items() if exports_onnx(m)}
            if backend == "onnxruntime" else None)
    result = evaluate_models(loaded, source.root, seq_ids, backend=backend, onnx_paths=onnx, camera=camera,
                             mirror=mirror)
    write_evaluation(result, out, source)
    click.echo(result.table1().to_string())
    for r in result.records:
        if r.metrics is None or r.note:
            click.echo(f"note: {r.model} on {r.seq}: {r.note}")
    click.echo(f"wrote {out}/report.html")
