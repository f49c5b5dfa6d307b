"""``avo-xai report``: assemble result folders into one HTML report or 300 dpi PNG sheets."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.option("--from", "folders", multiple=True, required=True,
              type=click.Path(path_type=Path), help="Result folder (repeatable, or several after one --from).")
@click.argument("more", nargs=-1, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["html", "png"]), default="html", show_default=True)
@click.option("--title", default="avo-xai report", show_default=True)
def report(folders, more, out, fmt, title) -> None:
    """Combine saliency, loss, consistency and evaluate results without recomputing."""
    from avo_xai.analyses import register_all
    from avo_xai.report.assemble import assemble

    register_all()  # the kinds a report is made of

    written = assemble(list(folders) + list(more), out, fmt=fmt, title=title)
    click.echo(f"wrote {written}")
