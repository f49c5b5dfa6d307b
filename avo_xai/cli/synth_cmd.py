"""``avo-xai synth``: render synthetic driving sequences in KITTI layout."""

from __future__ import annotations

import time
from pathlib import Path

import click

from avo_xai.errors import AvoXaiError


def parse_sequences(text: str) -> list[str]:
    """"00-10", "03,05,07" or "07" -> two-digit ids (the parser of every --seq option)."""
    from avo_xai.cli._common import parse_seqs

    return parse_seqs(text, "--seqs")


def parse_size(text: str, option: str = "--size", low: int = 16,
               high: tuple[int, int] = (2000, 4000)) -> tuple[int, int]:
    """``"HEIGHTxWIDTH"`` -> (h, w) within ``low``..``high``; errors name ``option``, the option
    the text came from."""
    parts = str(text).strip().lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise AvoXaiError(f"{option} {text!r}: give HEIGHTxWIDTH, e.g. 128x416")
    h, w = (int(v) for v in parts)
    if not (low <= h <= high[0] and low <= w <= high[1]):
        raise AvoXaiError(f"{option} {text}: height and width must lie in {low}..{high[0]} and {low}..{high[1]}")
    return h, w


@click.command()
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Root folder to write (KITTI odometry layout).")
@click.option("--seqs", default="00-10", show_default=True, help="Sequence ids: 07, 03,05 or 00-10.")
@click.option("--frames", type=click.IntRange(2, 100000), default=None,
              help="Frames per sequence (default: the built-in lengths).")
@click.option("--size", default="128x416", show_default=True, help="Image size HEIGHTxWIDTH.")
@click.option("--seed", type=int, default=None, help="World seed (default: the built-in seed).")
@click.option("--workers", type=click.IntRange(1, 64), default=None, help="Render processes (default 2).")
def synth(out: Path, seqs: str, frames: int | None, size: str, seed: int | None, workers: int | None) -> None:
    """Render synthetic driving sequences with poses, semantics and moving-object masks."""
    from avo_xai.data.builtin import BUILTIN_FRAMES, BUILTIN_SEED
    from avo_xai.data.synthetic import SequenceSpec, write_sequence

    h, w = parse_size(size)
    ids = parse_sequences(seqs)
    seed = BUILTIN_SEED if seed is None else seed
    t0 = time.perf_counter()
    rows = []
    for seq in ids:
        n = frames or BUILTIN_FRAMES.get(seq, 500)
        summary = write_sequence(SequenceSpec(seq=seq, n_frames=n, height=h, width=w, seed=seed), out,
                                 workers=workers)
        rows.append(summary)
        click.echo(f"sequence {seq}: {summary.n_frames} frames, {summary.path_length_m:.0f} m, "
                   f"{summary.stopped_frames} stopped, {summary.saturated_frames} saturated, "
                   f"moving objects in {summary.frames_with_moving_objects} frames "
                   f"(mean area {100 * summary.mean_moving_area:.1f}%), "
                   f"{summary.frames_per_second:.1f} frames/s")
    total = sum(r.n_frames for r in rows)
    secs = time.perf_counter() - t0
    size_mb = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file()) / 1e6
    click.echo(f"wrote {total} frames of {len(rows)} sequences to {out} in {secs:.0f} s "
               f"({total / secs:.1f} frames/s, {size_mb:.0f} MB on disk)")
