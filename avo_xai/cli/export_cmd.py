"""``avo-xai export``: one recurrent step of a model as ONNX, (pair, h, c) -> (xi, h, c)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.option("--model", "spec", required=True, help="Zoo name (avo, deepvo) or checkpoint path.")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--input-size", default=None, help="HEIGHTxWIDTH (default: the checkpoint's).")
def export(spec: str, out: Path, input_size: str | None) -> None:
    """Export one recurrent step for onnxruntime (dynamic batch, batch-first states)."""
    from avo_xai.cli._output import check_output_file, model_files
    from avo_xai.cli.synth_cmd import parse_size
    from avo_xai.models import zoo
    from avo_xai.models.onnx_export import export_step

    check_output_file(out, model_files(spec))  # never over the checkpoint; writable, before the export
    model, ckpt = zoo.load(spec)
    size = parse_size(input_size, "--input-size") if input_size else ckpt.input_size
    export_step(model, out, size)
    click.echo(f"wrote {out} ({ckpt.label}, input {size[0]}x{size[1]}, inputs pair/h/c, outputs xi/h_out/c_out)")
