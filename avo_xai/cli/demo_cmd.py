"""``avo-xai demo``: the main job on the built-in data, end to end.

Saliency, loss trace and consistency for built-in sequence 07, frames 100:150, with both
shipped models, assembled into one report (``reports/demo/report.html`` by default).
"""

from __future__ import annotations

import time
from pathlib import Path

import click


@click.command()
@click.option("--seq", default="07", show_default=True)
@click.option("--frames", "frame_range", default="100:150", show_default=True)
@click.option("--steps", type=click.IntRange(2, 4096), default=50, show_default=True)
@click.option("--runs", type=click.Path(file_okay=False, path_type=Path), default=Path("runs/demo"), show_default=True,
              help="Where the three result folders go.")
@click.option("--out", type=click.Path(path_type=Path), default=Path("reports/demo/report.html"), show_default=True)
def demo(seq, frame_range, steps, runs, out) -> None:
    """Run saliency, loss and consistency on the built-in data and assemble the report."""
    from avo_xai.cli.main import cli

    t0 = time.perf_counter()
    common = ["--seq", seq, "--frames", frame_range, "--models", "avo,deepvo"]
    plan = [
        ("saliency", ["saliency", *common, "--steps", str(steps), "--out", str(runs / "saliency")]),
        ("loss", ["loss", *common, "--out", str(runs / "loss")]),
        ("consistency", ["consistency", *common, "--steps", str(steps), "--out", str(runs / "consistency")]),
    ]
    for name, args in plan:
        click.secho(f"== avo-xai {' '.join(args)}", bold=True)
        t = time.perf_counter()
        cli.main(args=args, prog_name="avo-xai", standalone_mode=False)
        click.echo(f"   ({name}: {time.perf_counter() - t:.0f} s)")
    cli.main(args=["report", "--from", str(runs / "saliency"), str(runs / "loss"), str(runs / "consistency"),
                   "--out", str(out), "--title", f"avo-xai demo: built-in sequence {seq}, frames {frame_range}"],
             prog_name="avo-xai", standalone_mode=False)
    click.secho(f"demo finished in {time.perf_counter() - t0:.0f} s; open {out}", bold=True)
