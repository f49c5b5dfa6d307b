"""``avo-xai export``: one recurrent step of a model as ONNX, (pair, h, c) -> (xi, h, c)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.option("--model", "spec", required=True, help="A model that exports an ONNX step: a zoo name (avo, deepvo) or "
              "an avo-xai checkpoint path.")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--input-size", default=None, help="HEIGHTxWIDTH (default: the checkpoint's).")
def export(spec: str, out: Path, input_size: str | None) -> None:
    """Export one recurrent step for onnxruntime (dynamic batch, batch-first states)."""
    from avo_xai.cli._output import check_output_file, model_files
    from avo_xai.cli.synth_cmd import parse_size
    from avo_xai.errors import CheckpointError
    from avo_xai.models.capabilities import exports_onnx
    from avo_xai.models.registry import display_name, load_model

    # never over the checkpoint or a file avo-xai did not write; writable, before the export
    check_output_file(out, model_files(spec), kind="onnx")
    model, card = load_model(spec)
    if not exports_onnx(model):
        raise CheckpointError(f"--model {spec}: {display_name(spec, card)} has no ONNX export (the export_onnx "
                              "capability); avo-xai's own checkpoints have one")
    size = parse_size(input_size, "--input-size") if input_size else card.input_size
    model.export_onnx(out, size)
    click.echo(f"wrote {out} ({display_name(spec, card)}, input {size[0]}x{size[1]}, inputs pair/h/c, outputs "
               "xi/h_out/c_out)")
