"""Option parsing and data-source resolution shared by the subcommands."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import click

from avo_xai.errors import AvoXaiError


@dataclass(frozen=True)
class DataSource:
    """Where sequences come from: a KITTI root, or the built-in synthetic data."""

    root: Path
    label: str
    builtin: bool


def resolve_data(kitti_root: str | None, seqs: list[str], quiet: bool = False) -> DataSource:
    """The KITTI root given (option or $AVO_XAI_KITTI_ROOT), else the built-in data (said aloud)."""
    from avo_xai.data.kitti import KittiOdometry, resolve_kitti_root

    root = resolve_kitti_root(kitti_root)
    if root is not None:
        KittiOdometry(root)  # validates, one-line error if it is not a KITTI root
        return DataSource(root=root, label=f"KITTI odometry at {root}", builtin=False)
    from avo_xai.data.builtin import BUILTIN_SEED, builtin_dir, ensure_builtin

    if not quiet:
        click.echo(f"avo-xai: no --kitti-root given: using the built-in synthetic data ({builtin_dir()})", err=True)
    root = ensure_builtin(seqs, progress=not quiet)
    return DataSource(root=root, label=f"built-in synthetic data (seed {BUILTIN_SEED})", builtin=True)


def split_list(text: str, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise AvoXaiError(f"{what} is empty; give a comma-separated list")
    return items


def parse_seqs(text: str) -> list[str]:
    from avo_xai.data.kitti import normalise_sequence_id

    out = []
    for part in split_list(text, "--seq"):
        if "-" in part:
            a, b = part.split("-", 1)
            out += [normalise_sequence_id(k) for k in range(int(a), int(b) + 1)]
        else:
            out.append(normalise_sequence_id(part))
    return out


kitti_root_option = click.option(
    "--kitti-root", default=None, metavar="DIR",
    help="KITTI odometry root (or $AVO_XAI_KITTI_ROOT); default: the built-in synthetic data.")
models_option = click.option(
    "--models", default="avo,deepvo", show_default=True,
    help="Comma-separated zoo names or checkpoint paths.")
