"""``avo-xai train``: train AVO or DeepVO with the paper's loss (or it with learned axis weights) on the
built-in data or KITTI."""

from __future__ import annotations

from pathlib import Path

import click

from avo_xai.cli._common import camera_option, device_option, kitti_root_option, parse_seqs, resolve_data, split_list


@click.command()
@click.option("--model", "arch", type=click.Choice(["avo", "deepvo"]), required=True)
@click.option("--config", "config_name", default="small", show_default=True, help="Model configuration.")
@kitti_root_option
@click.option("--train-seqs", default="00,01,02,08,09", show_default=True)
@camera_option
@click.option("--epochs", type=click.IntRange(1, 10000), default=30, show_default=True)
@click.option("--batch-size", type=click.IntRange(1, 1024), default=8, show_default=True)
@click.option("--min-len", type=click.IntRange(1, 1000), default=4, show_default=True,
              help="Shortest random sub-sequence (frame pairs).")
@click.option("--max-len", type=click.IntRange(1, 1000), default=12, show_default=True)
@click.option("--len-warmup", type=click.IntRange(0, 10000), default=0, show_default=True,
              help="Epochs that train on windows of --min-len only before random lengths start.")
@click.option("--lr", type=float, default=1e-4, show_default=True, help="Adam learning rate (paper: 1e-4).")
@click.option("--lr-decay", is_flag=True, help="Cosine decay of the learning rate to 5 % over --epochs.")
@click.option("--threads", type=click.IntRange(1, 256), default=None, help="Torch threads (default: all cores).")
@click.option("--patience", type=click.IntRange(1, 1000), default=6, show_default=True,
              help="Early stopping: epochs without a better validation loss.")
@click.option("--flip", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Probability of mirroring a training window (the paper uses none).")
@click.option("--gray", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Probability of showing a training window in gray, as a gray camera (KITTI image_0) records it.")
@click.option("--photometric", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Probability of another camera response for a window: gamma, contrast and brightness alike "
                   "on both frames, sensor noise on each.")
@click.option("--skip", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Share of training batches whose windows take every other frame (twice the motion).")
@click.option("--static-pairs", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Per step: probability of replacing the pair by frame t twice, with a zero-motion target.")
@click.option("--reversed-pairs", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Per step: probability of feeding (t, t-1), with the inverse motion as target.")
@click.option("--black-pairs", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Per step: probability of a black pair, with a zero-motion target.")
@click.option("--static-views", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Share of static pairs whose frame is first seen another way (shifted, zoomed, rolled, "
                   "blurred, textured): identical frames mean no motion whatever the scene.")
@click.option("--drop-frames", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Per step: probability of skipping a frame (twice the motion at a step the memory "
                   "cannot predict).")
@click.option("--extra-seeds", default=None,
              help="Also train on the training sequences of more built-in worlds, rendered with these "
                   "generator seeds (comma-separated; built-in data only). SEEDxK renders that world with K "
                   "times the moving traffic, e.g. 2029x2.5.")
@click.option("--precision", type=click.Choice(["fp32", "bf16"]), default="fp32", show_default=True,
              help="bf16: the encoder under bfloat16 autocast (the LSTM, head and loss stay float32); "
                   "1.9x faster steps measured on a CPU with AMX, 13x slower on one without "
                   "(AVX2 only; benchmarks/train_bench.py).")
@click.option("--ema", type=click.FloatRange(0, 1, max_open=True), default=0.0, show_default=True,
              help="Validate and save an exponential moving average of the weights with this decay per "
                   "batch (e.g. 0.995; 0: the raw weights).")
@click.option("--loss-weighting", type=click.Choice(["paper", "learned"]), default="paper", show_default=True,
              help="learned: the paper's loss with a learned precision per axis (Kendall and Cipolla's "
                   "homoscedastic weighting), so that unreadable road vibration stops outweighing yaw and "
                   "speed; validation also reports the paper's loss.")
@click.option("--weight-warmup", type=click.IntRange(0, 10000), default=0, show_default=True,
              help="With --loss-weighting learned: epochs on the paper's weights before the axis precisions "
                   "start to learn.")
@click.option("--input-size", default=None, help="HEIGHTxWIDTH fed to the network (default: the config's).")
@click.option("--eval-seqs", default=None, help="After training, evaluate on these sequences and record the metrics.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--init", "init", default=None, type=click.Path(exists=True, dir_okay=False),
              help="Fine-tune: start from this checkpoint (same architecture and configuration).")
@click.option("--resume", is_flag=True, help="Continue the run whose state sits beside --out.")
@device_option
@click.option("--tf32", is_flag=True, help="On a GPU, let matmuls and convolutions use TF32 (faster, ~1e-3 "
              "relative precision); no effect on the CPU.")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Checkpoint to write.")
def train(arch, config_name, kitti_root, train_seqs, camera, epochs, batch_size, min_len, max_len, len_warmup, lr,
          lr_decay, threads, patience, flip, extra_seeds, input_size, eval_seqs, seed, init, skip, precision,
          ema, loss_weighting, weight_warmup, resume, device, tf32, out, static_pairs=0.0, reversed_pairs=0.0,
          black_pairs=0.0, drop_frames=0.0, gray=0.0, photometric=0.0,
          static_views=0.0) -> None:
    """Train a VO model (Adam, random sub-sequences, early stopping on 5 % held-out data)."""
    from avo_xai.cli.synth_cmd import parse_size
    from avo_xai.errors import AvoXaiError
    from avo_xai.models.vonet.config import get_config
    from avo_xai.training.trainer import TrainSettings
    from avo_xai.training.trainer import train as run_training

    from avo_xai._device import resolve_device

    dev = resolve_device(device)
    if min_len > max_len:
        raise AvoXaiError(f"--min-len {min_len} exceeds --max-len {max_len}")
    eval_ids = parse_seqs(eval_seqs, "--eval-seqs") if eval_seqs else None  # a bad value fails before training
    from avo_xai.cli._output import data_inputs
    from avo_xai.training.trainer import check_outputs

    # never over --init, the data or a file avo-xai did not write (checkpoint, state, history); before training
    check_outputs(out, [init, *data_inputs(kitti_root)], resume)
    seqs = parse_seqs(train_seqs, "--train-seqs")
    config = get_config(config_name)
    if input_size:
        config = config.with_input_size(parse_size(input_size, "--input-size"))
    source = resolve_data(kitti_root, seqs)
    extra_roots, label = (), source.label
    if extra_seeds:
        from avo_xai.data.builtin import BUILTIN_SEED, ensure_builtin

        if not source.builtin:
            raise AvoXaiError("--extra-seeds renders more built-in worlds; it does not combine with --kitti-root")
        worlds = parse_worlds(extra_seeds)
        seeds = [sd for sd, _ in worlds]
        if BUILTIN_SEED in seeds or len(set(seeds)) != len(seeds):
            raise AvoXaiError(f"--extra-seeds {extra_seeds}: seeds must differ from each other and from the "
                              f"built-in seed {BUILTIN_SEED}")
        extra_roots = tuple(str(ensure_builtin(seqs, seed=sd, traffic=k)) for sd, k in worlds)
        names = [str(BUILTIN_SEED)] + [str(sd) if k == 1.0 else f"{sd} with {k:g}x traffic" for sd, k in worlds]
        label = f"built-in synthetic data (seeds {', '.join(names)})"
    settings = TrainSettings(arch=arch, config=config, train_seqs=tuple(seqs), data_root=str(source.root),
                             data_label=label, extra_roots=extra_roots, camera=camera, epochs=epochs, batch_size=batch_size,
                             min_len=min_len, max_len=max_len, lr=lr, patience=patience, flip=flip, seed=seed,
                             lr_decay=lr_decay, threads=threads, len_warmup=len_warmup,
                             init=str(init) if init else None, skip=skip, precision=precision, ema=ema,
                             loss_weighting=loss_weighting, weight_warmup=weight_warmup,
                             static_pairs=static_pairs, reversed_pairs=reversed_pairs, black_pairs=black_pairs,
                             drop_frames=drop_frames, gray=gray, photometric=photometric,
                             static_views=static_views)
    if tf32 and dev.type == "cuda":
        import torch

        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    result = run_training(settings, out, resume=resume, device=dev)
    click.echo(f"trained {arch}/{config.name}: {result.epochs_run} epochs in {result.seconds / 60:.1f} min, "
               f"best validation loss {result.best_val_loss:.4f} at epoch {result.best_epoch}"
               + (" (early stop)" if result.stopped_early else ""))
    if eval_seqs:
        from avo_xai.evaluation.evaluate import stamp_metrics

        metrics = stamp_metrics(out, resolve_data(kitti_root, eval_ids, quiet=True), eval_ids)
        for seq, m in metrics.items():
            click.echo(f"  sequence {seq}: t_rel {m['t_rel_percent']}%  r_rel {m['r_rel_deg_per_100m']} deg/100m")
    click.echo(f"wrote {out}")


def parse_worlds(text: str) -> list[tuple[int, float]]:
    """``--extra-seeds``: SEED or SEEDxK (K: the traffic multiplier), comma-separated."""
    from avo_xai.data.builtin import MAX_TRAFFIC
    from avo_xai.errors import AvoXaiError

    worlds = []
    for item in split_list(text, "--extra-seeds"):
        seed, times, dense = item.lower().partition("x")
        try:
            world = (int(seed), float(dense) if times else 1.0)
        except ValueError:
            raise AvoXaiError(f"--extra-seeds {text!r}: give integer seeds, each optionally xK for K times the "
                              "traffic, e.g. 2027,2028,2029x2.5") from None
        if not 0.0 <= world[1] <= MAX_TRAFFIC:
            raise AvoXaiError(f"--extra-seeds {item}: the traffic multiplier must lie between 0 and {MAX_TRAFFIC:g}")
        worlds.append(world)
    return worlds
