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


#: the most sequences one command takes (KITTI has 22; ids are checked against the disk later)
MAX_SEQUENCES = 100


def split_list(text: str, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise AvoXaiError(f"{what} is empty; give a comma-separated list")
    return items


def parse_seqs(text: str, option: str = "--seq") -> list[str]:
    """``"07"``, ``"03,05,07"`` or ``"03-07"`` (inclusive, upwards) -> two-digit sequence ids;
    anything else is a one-line error naming ``option`` and the part at fault."""
    out: list[str] = []
    for part in split_list(text, option):
        ends = [e.strip() for e in part.split("-")]
        if not all(e.isdigit() for e in ends) or len(ends) > 2:
            raise AvoXaiError(f"{option} {part}: not a sequence id or range; give ids like 07, a list "
                              "03,05 or a range 03-07")
        first, last = int(ends[0]), int(ends[-1])
        if last < first:
            raise AvoXaiError(f"{option} {part}: a range runs upwards, e.g. {last:02d}-{first:02d}")
        if last - first >= MAX_SEQUENCES:
            raise AvoXaiError(f"{option} {part}: a range of {last - first + 1} sequences; KITTI has 22 (00-21), give "
                              "the ones on disk")
        out += [f"{k:02d}" for k in range(first, last + 1)]
    twice = sorted({s for s in out if out.count(s) > 1})
    if twice:
        raise AvoXaiError(f"{option} {text} names {', '.join(twice)} more than once; give each sequence once")
    if len(out) > MAX_SEQUENCES:
        raise AvoXaiError(f"{option} {text}: {len(out)} sequences; give at most {MAX_SEQUENCES}")
    return out


kitti_root_option = click.option(
    "--kitti-root", default=None, metavar="DIR",
    help="KITTI odometry root (or $AVO_XAI_KITTI_ROOT); default: the built-in synthetic data.")
models_option = click.option(
    "--models", default="avo,deepvo", show_default=True,
    help="Comma-separated zoo names (avo, deepvo), avo-xai checkpoint paths, deepvo-pytorch:PATH[:HxW] "
         "(a DeepVO-pytorch state_dict; default 184x608), monodepth2:DIR[:HxW] (a monodepth2 weights "
         "folder with pose_encoder.pth and pose.pth; default 192x640), sc-sfmlearner:FILE[:HxW] (an "
         "SC-SfMLearner pose checkpoint; default 256x832) or python:FILE.py[:FACTORY] (your own module: "
         "the file is imported, which runs it; load only files you trust).")
camera_option = click.option(
    "--camera", default=None, help="Camera folder (default: image_2 if present, else image_0).")
device_option = click.option(
    "--device", default="auto", show_default=True, metavar="DEVICE",
    help="cpu, cuda, cuda:N, or auto (CUDA when present).")


def cluster_options(fn):
    """``--workers``, ``--ray-address`` and ``--shard-frames`` (saliency, consistency)."""
    for opt in reversed([
        click.option("--workers", type=int, default=None, metavar="N",
                     help="Run the shards on a local Ray cluster of N worker processes "
                          "(pip install 'avo-xai[cluster]')."),
        click.option("--ray-address", default=None, metavar="ADDR",
                     help="Run the shards on the running Ray cluster at ADDR (ray start --head prints it); "
                          "the data and the cache folder must be at the same paths on every node, and "
                          "--device cuda asks it for a GPU a shard (auto means this machine's view)."),
        click.option("--shard-frames", type=click.IntRange(1, 100000), default=None, metavar="N",
                     help="Frames per shard (default 25). The number of workers does not change the results; another shard size changes only float rounding."),
    ]):
        fn = opt(fn)
    return fn


def open_runner(workers, ray_address, device):
    """The runner of the cluster options (serial without them); close it when done."""
    from avo_xai.cluster import make_runner

    return make_runner(workers, ray_address, device=str(device) if device is not None else None)


def one_seq(text: str, command: str) -> str:
    """The single sequence of a command that runs one at a time; a list is a one-line error
    rather than a silent choice of its first id."""
    seqs = parse_seqs(text)
    if len(seqs) != 1:
        raise AvoXaiError(f"--seq {text}: avo-xai {command} runs one sequence at a time; run it once per sequence "
                          "(saliency and consistency take lists)")
    return seqs[0]


def driver_device(runner, device):
    """Where the driver loads the models: ``device`` when it runs them itself; on a cluster the
    workers move them to the device, so the driver keeps them on the CPU."""
    return device if runner.kind == "serial" else "cpu"
