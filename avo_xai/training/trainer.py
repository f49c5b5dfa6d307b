"""The training loop: Adam (the paper's optimiser and learning rate), random sub-sequences of
random lengths, 5 % held out for validation, early stopping, resumable state, seeded."""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from avo_xai._fs import atomic_file
from avo_xai._hardware import cpu_has_native_bf16
from avo_xai._progress import tqdm
from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.models.checkpoint import save_checkpoint
from avo_xai.models.config import ModelConfig
from avo_xai.models.vonet import VONet
from avo_xai.training.data import (
    SequenceData,
    WindowSampler,
    load_sequence_data,
    make_batch,
)
from avo_xai.training.loss import PaperLoss, target_statistics, training_criterion


@dataclass
class TrainSettings:
    """Every knob of a training run (stored in the checkpoint's provenance)."""

    arch: str
    config: ModelConfig
    train_seqs: tuple[str, ...]
    data_root: str
    data_label: str
    camera: str | None = None
    epochs: int = 30
    batch_size: int = 8
    min_len: int = 4
    max_len: int = 12
    lr: float = 1e-4
    val_fraction: float = 0.05
    patience: int = 6
    flip: float = 0.0  # probability of mirroring a window (0: none, as in the paper)
    seed: int = 0
    threads: int | None = None
    lr_decay: bool = False  # cosine decay of the learning rate to 5 % over the epochs
    len_warmup: int = 0  # the first epochs train on windows of min_len only (encoder first)
    init: str | None = None  # fine-tune: start from this checkpoint's weights
    skip: float = 0.0  # share of batches that take every other frame (faster motion, more variety)
    extra_roots: tuple[str, ...] = ()  # more KITTI roots whose train_seqs join the training set
    precision: str = "fp32"  # "bf16": the encoder under bfloat16 autocast (AMX / AVX512-BF16 CPUs)
    ema: float = 0.0  # decay per batch of an exponential moving average of the weights (0: none)
    loss_weighting: str = "paper"  # "learned": the paper's loss with learned axis precisions
    weight_warmup: int = 0  # with "learned": epochs on the paper's weights before the precisions learn

    def to_dict(self) -> dict:
        d = asdict(self)
        d["config"] = self.config.to_dict()
        d["train_seqs"] = list(self.train_seqs)
        d["extra_roots"] = list(self.extra_roots)
        # settings of runs from before these options compare equal
        for key, default in (("extra_roots", []), ("precision", "fp32"), ("ema", 0.0), ("loss_weighting", "paper"),
                             ("weight_warmup", 0)):
            if d[key] == default:
                del d[key]
        return d


@dataclass
class TrainResult:
    checkpoint: Path
    sha256: str
    epochs_run: int
    best_epoch: int
    best_val_loss: float
    seconds: float
    history: list[dict] = field(default_factory=list)
    stopped_early: bool = False


def state_path(out: Path) -> Path:
    """Where the resumable training state of ``out`` lives (weights, optimiser, counters)."""
    return out.with_name(out.name + ".state")


def _encoder_dtype(precision: str) -> torch.dtype | None:
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    raise AvoXaiError(f"unknown training precision {precision!r}; choose fp32 or bf16")


def _validate(model: VONet, criteria: list[torch.nn.Module], data: list[SequenceData], batches) -> list[float]:
    """Mean per-frame value of each criterion over the held-out windows."""
    model.eval()
    totals, count = [0.0] * len(criteria), 0
    with torch.no_grad():
        for windows in batches:
            pairs, T = make_batch(data, windows)
            xi, _ = model(pairs)
            for k, criterion in enumerate(criteria):
                loss = criterion(xi, T)
                totals[k] += float(loss.sum())
            count += loss.numel()
    return [t / max(count, 1) for t in totals]


def train(settings: TrainSettings, out: str | os.PathLike, resume: bool = False,
          progress: bool = True) -> TrainResult:
    """Train and write the best model (by validation loss) to ``out``."""
    out = Path(out)
    t_start = time.perf_counter()
    encoder_dtype = _encoder_dtype(settings.precision)  # refuse a bad value before loading the data
    if encoder_dtype is torch.bfloat16 and cpu_has_native_bf16() is False:
        warnings.warn("--precision bf16 on a CPU without AMX or AVX512-BF16: autocast emulates bfloat16 "
                      "there and training runs many times slower (13x measured); use --precision fp32",
                      stacklevel=2)
    torch.set_num_threads(settings.threads or os.cpu_count() or 1)
    torch.manual_seed(settings.seed)
    size = tuple(settings.config.input_size)
    data = [load_sequence_data(Path(root), s, size, settings.camera, progress)
            for root in (settings.data_root, *settings.extra_roots) for s in settings.train_seqs]
    sampler = WindowSampler([d.n_pairs for d in data], settings.min_len, settings.max_len,
                            settings.batch_size, settings.val_fraction, seed=settings.seed, skip=settings.skip)
    train_targets = np.concatenate([d.xi_star[m] for d, m in zip(data, sampler.train_mask)])
    mean, cov = target_statistics(train_targets)
    model = VONet(settings.arch, settings.config)
    init_info = None
    if settings.init and not resume:
        from avo_xai.models.checkpoint import load_checkpoint, load_into

        init_ckpt = load_checkpoint(settings.init)
        # another architecture or configuration is an error; another input size is a fine-tune
        load_into(model, init_ckpt, any_input_size=True)
        prov = init_ckpt.provenance
        before = prov.get("settings") or {}
        split = ("seed", "val_fraction", "train_seqs", "data_root", "extra_roots")
        if any(before.get(k, []) != settings.to_dict().get(k, []) for k in split):
            warnings.warn(f"{settings.init} was trained with another validation split (seed, "
                          "val_fraction, train_seqs or data differ): the validation loss of this run "
                          "includes frames that model trained on", stacklevel=2)
        init_info = {"path": str(settings.init), "sha256": init_ckpt.sha256, "epochs": prov.get("epochs"),
                     "training_seconds": prov.get("training_seconds"), "settings": prov.get("settings"),
                     "init": prov.get("init")}
    # after the initial weights: the head works in units of this run's training targets
    model.set_target_statistics(torch.as_tensor(mean), torch.as_tensor(np.sqrt(np.diag(cov))))
    model.to(memory_format=torch.channels_last)  # about 1.5x faster convolutions on CPUs
    # the weights that are validated and saved: the moving average where there is one
    averaged = (AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(settings.ema), use_buffers=True)
                if settings.ema else None)
    kept = averaged.module if averaged is not None else model
    try:
        criterion = training_criterion(settings.loss_weighting, cov)
    except ValueError as exc:
        raise AvoXaiError(str(exc)) from None
    # the paper's loss is what validation reports (and what the analyses trace) in every run
    criteria = [criterion] if isinstance(criterion, PaperLoss) else [criterion, PaperLoss(cov)]
    # the axis variances learn 10x faster than the network, so that they settle within the first
    # epochs (at the network's rate a log-variance needs thousands of steps to reach the residual)
    groups = [{"params": list(model.parameters())}]
    if list(criterion.parameters()):
        groups.append({"params": list(criterion.parameters()), "lr": 10 * settings.lr})
    opt = torch.optim.Adam(groups, lr=settings.lr)
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=settings.epochs, eta_min=0.05 * settings.lr)
             if settings.lr_decay else None)
    start_epoch, best, best_epoch, since_best, history = 0, float("inf"), -1, 0, []
    spath = state_path(out)
    if resume:
        if not spath.is_file():
            raise AvoXaiError(f"nothing to resume: {spath} does not exist; drop --resume to start afresh")
        state = torch.load(spath, map_location="cpu", weights_only=False)
        if state["settings"] != settings.to_dict():
            raise AvoXaiError(f"{spath} was written with other settings; resume with the same options "
                              "or drop --resume")
        model.load_state_dict(state["model"])
        if state.get("criterion"):
            criterion.load_state_dict(state["criterion"])
        if averaged is not None:
            averaged.load_state_dict(state["ema"])
        opt.load_state_dict(state["optimizer"])
        if sched is not None and state.get("scheduler"):
            sched.load_state_dict(state["scheduler"])
        start_epoch, best, best_epoch = state["epoch"], state["best"], state["best_epoch"]
        since_best, history = state["since_best"], state["history"]
        if history:  # seconds count the whole run, across interruptions
            t_start -= history[-1]["seconds"]
        torch.set_rng_state(state["torch_rng"])
    elif spath.exists() or out.exists():
        pass  # a fresh run overwrites; --resume continues instead
    provenance = {
        "data": settings.data_label, "data_root": settings.data_root, "train_seqs": list(settings.train_seqs),
        "extra_roots": list(settings.extra_roots),
        "n_train_pairs": sampler.n_train_pairs, "n_val_pairs": sampler.n_val_pairs,
        "settings": settings.to_dict(), "init": init_info,
    }
    flip_rng = np.random.default_rng(settings.seed + 7)
    stopped_early = False
    for epoch in range(start_epoch, settings.epochs):
        model.train()
        # learned precisions wait until the network reads every axis: started at once, they settle on
        # the first axes it learns (speed, pitch) and the weight leaves yaw before it is learned
        for p in criterion.parameters():
            p.requires_grad_(epoch >= settings.weight_warmup)
        batches = sampler.train_batches(settings.seed * 100003 + epoch,
                                        max_len=settings.min_len if epoch < settings.len_warmup else None)
        running = None
        bar = tqdm(batches, desc=f"{settings.arch} epoch {epoch + 1}/{settings.epochs}", unit="batch",
                   disable=not progress, leave=False)
        for windows in bar:
            flip = flip_rng.random(len(windows)) < settings.flip
            pairs, T = make_batch(data, windows, flip if settings.flip > 0 else None)
            xi, _ = model(pairs, encoder_dtype=encoder_dtype)
            loss = criterion(xi, T).mean()
            if not torch.isfinite(loss):
                raise NumericalError(f"training loss became {float(loss)} at epoch {epoch + 1}; lower --lr "
                                     f"or resume from {spath} with other settings")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if averaged is not None:
                averaged.update_parameters(model)
            value = loss.item()
            running = value if running is None else 0.95 * running + 0.05 * value
            bar.set_postfix(loss=f"{running:.3f}")
        bar.close()
        if sched is not None:
            sched.step()
        val, *val_paper = _validate(kept, criteria, data, sampler.val_batches())
        history.append({"epoch": epoch + 1, "train_loss": running, "val_loss": val,
                        **({"val_paper_loss": val_paper[0]} if val_paper else {}),
                        **({"axis_scales": criterion.axis_scales()} if hasattr(criterion, "axis_scales") else {}),
                        "seconds": round(time.perf_counter() - t_start, 1)})
        improved = val < best
        if improved:
            best, best_epoch, since_best = val, epoch + 1, 0
            save_checkpoint(out, kept, mean, cov, provenance | {
                "epochs": epoch + 1, "best_epoch": best_epoch, "val_loss": best, "history": history})
        else:
            since_best += 1
        if progress:
            tqdm.write(f"epoch {epoch + 1}: train {running:.4f}  val {val:.4f}"
                       + (f" (paper's loss {val_paper[0]:.4f})" if val_paper else "") + ("  (best)" if improved else ""))
        with atomic_file(spath, "wb") as fh:
            torch.save({"settings": settings.to_dict(), "model": model.state_dict(), "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict() if sched is not None else None,
                        "ema": averaged.state_dict() if averaged is not None else None,
                        "criterion": criterion.state_dict(),
                        "epoch": epoch + 1, "best": best, "best_epoch": best_epoch, "since_best": since_best,
                        "history": history, "torch_rng": torch.get_rng_state()}, fh)
        if since_best >= settings.patience:
            stopped_early = True
            break
    if best_epoch < 0:
        raise AvoXaiError(f"no epoch was run (the state in {spath} is already at epoch {start_epoch}); "
                          "raise --epochs to continue")
    # the final provenance records the whole run, not only the epochs up to the best one
    from avo_xai.models.checkpoint import load_checkpoint

    ckpt = load_checkpoint(out)
    model.load_state_dict(ckpt.state_dict)
    sha = save_checkpoint(out, model, mean, cov, ckpt.provenance | {
        "epochs": len(history), "history": history, "stopped_early": stopped_early,
        "training_seconds": round(time.perf_counter() - t_start, 1)})
    (out.with_name(out.name + ".history.json")).write_text(json.dumps(history, indent=1))
    return TrainResult(checkpoint=out, sha256=sha, epochs_run=len(history), best_epoch=best_epoch,
                       best_val_loss=best, seconds=time.perf_counter() - t_start, history=history,
                       stopped_early=stopped_early)
