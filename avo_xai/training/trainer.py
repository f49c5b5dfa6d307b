"""The training loop: Adam (the paper's optimiser and learning rate), random sub-sequences of
random lengths, 5 % held out for validation, early stopping, resumable state, seeded."""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from avo_xai import __version__
from avo_xai._fs import OUTPUT_KEY, TRAINING_STATE_FORMAT, atomic_file, check_output_file
from avo_xai._hardware import cpu_has_native_bf16
from avo_xai._progress import tqdm
from avo_xai.errors import AvoXaiError, CheckpointError, DataError, NumericalError
from avo_xai.models.vonet.checkpoint import (
    load_checkpoint,
    load_into,
    plain,
    save_checkpoint,
    target_statistics_problem,
)
from avo_xai.models.vonet.config import ModelConfig
from avo_xai.models.vonet.network import VONet
from avo_xai.training.data import (
    PairEdits,
    Photometric,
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
    gray: float = 0.0  # probability of showing a window in gray (a gray camera's frames, e.g. KITTI image_0)
    photometric: float = 0.0  # probability of another camera response (gamma, contrast, brightness, noise)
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
    # per-step probabilities of static, reversed and black pairs and of dropped frames (PairEdits)
    static_pairs: float = 0.0
    reversed_pairs: float = 0.0
    black_pairs: float = 0.0
    drop_frames: float = 0.0
    static_views: float = 0.0  # share of static steps seen through a random StaticView

    def pair_edits(self) -> PairEdits:
        return PairEdits(static=self.static_pairs, reversed=self.reversed_pairs, black=self.black_pairs,
                         drop=self.drop_frames, static_views=self.static_views)

    def to_dict(self) -> dict:
        """The settings as plain JSON values (provenance, the training state, resume checks)."""
        d = asdict(self)
        d["config"] = self.config.to_dict()
        d["train_seqs"] = list(self.train_seqs)
        d["extra_roots"] = list(self.extra_roots)
        # plain JSON values only (no tuples, paths or numpy scalars): the dict goes into weights-only
        # state and checkpoint files, and --resume compares it with the stored one exactly
        return json.loads(json.dumps(plain(d)))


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


def history_path(out: Path) -> Path:
    """Where the epoch records of the run that wrote ``out`` go when it finishes."""
    return out.with_name(out.name + ".history.json")


def check_outputs(out: str | os.PathLike, inputs: Sequence[str | os.PathLike | None] = (),
                  resume: bool = False) -> Path:
    """Check the checkpoint ``out`` and its side files before any work; returns ``out`` absolute.

    Each may exist only as an earlier avo-xai output of its own kind (checkpoint, training state,
    history), which a run replaces; anything else (a user's file of any name, a checkpoint of
    another project) raises :class:`~avo_xai.errors.OutputError`. With ``resume`` the state is
    left to the resume checks, which read it."""
    path = check_output_file(out, inputs, kind="checkpoint")
    if not resume:
        check_output_file(state_path(Path(out)), inputs, what=f"--out {out}: its training state",
                          kind="training-state")
    check_output_file(history_path(Path(out)), inputs, what=f"--out {out}: its history", kind="training-history")
    return path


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
            device = next(model.parameters()).device
            pairs, T = pairs.to(device), T.to(device)
            xi, _ = model(pairs)
            for k, criterion in enumerate(criteria):
                loss = criterion(xi, T)
                totals[k] += float(loss.sum())
            count += loss.numel()
    return [t / max(count, 1) for t in totals]


def train(settings: TrainSettings, out: str | os.PathLike, resume: bool = False,
          progress: bool = True, device: torch.device | str = "cpu") -> TrainResult:
    """Train on ``device`` and write the best model (by validation loss) to ``out``."""
    run = _set_up(settings, Path(out), resume, progress, torch.device(device))
    if run.state is not None:
        _resume(run, run.state)
    # a fresh run replaces an earlier avo-xai checkpoint and state (no other file); --resume continues
    stopped_early = False
    for epoch in range(run.start_epoch, settings.epochs):
        running = _train_epoch(run, epoch)
        if _validate_and_save(run, epoch, running):
            stopped_early = True
            break
    return _finish(run, stopped_early)


@dataclass
class _Run:
    """What the steps of one training run share: data, model, optimiser and the counters."""

    settings: TrainSettings
    out: Path
    device: torch.device
    spath: Path
    progress: bool
    t_start: float
    encoder_dtype: torch.dtype | None
    data: list[SequenceData]
    sampler: WindowSampler
    mean: np.ndarray
    cov: np.ndarray
    model: VONet
    averaged: AveragedModel | None
    kept: torch.nn.Module
    criterion: torch.nn.Module
    criteria: list[torch.nn.Module]
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler | None
    provenance: dict
    flip_rng: np.random.Generator
    gray_rng: np.random.Generator
    state: dict | None  # the training state to resume from
    start_epoch: int = 0
    best: float = float("inf")
    best_epoch: int = -1
    since_best: int = 0
    history: list[dict] = field(default_factory=list)


def _set_up(settings: TrainSettings, out: Path, resume: bool, progress: bool,
            device: torch.device = torch.device("cpu")) -> _Run:
    """Data, split, target statistics, model (with initial weights), loss, optimiser, schedule."""
    t_start = time.perf_counter()
    encoder_dtype = _encoder_dtype(settings.precision)  # refuse a bad value before loading the data
    try:
        edits = settings.pair_edits()
    except ValueError as exc:
        raise AvoXaiError(str(exc)) from None
    if encoder_dtype is torch.bfloat16 and cpu_has_native_bf16() is False:
        warnings.warn("--precision bf16 on a CPU without AMX or AVX512-BF16: autocast emulates bfloat16 "
                      "there and training runs many times slower (13x measured); use --precision fp32",
                      stacklevel=3)
    check_outputs(out, [settings.init], resume)  # never over a file avo-xai did not write
    # the state is read before the data, so that a bad file fails at once
    state = _read_resume_state(settings, state_path(out)) if resume else None
    torch.set_num_threads(settings.threads or os.cpu_count() or 1)
    torch.manual_seed(settings.seed)
    size = tuple(settings.config.input_size)
    data = [load_sequence_data(Path(root), s, size, settings.camera, progress)
            for root in (settings.data_root, *settings.extra_roots) for s in settings.train_seqs]
    sampler = WindowSampler([d.n_pairs for d in data], settings.min_len, settings.max_len,
                            settings.batch_size, settings.val_fraction, seed=settings.seed, skip=settings.skip,
                            edits=edits)
    train_targets = np.concatenate([d.xi_star[m] for d, m in zip(data, sampler.train_mask)])
    mean, cov = target_statistics(train_targets)
    # the checkpoint would refuse these statistics on load: say so before training, not after
    problem = target_statistics_problem(mean, cov)
    if problem:
        raise DataError(f"the training targets of sequences {', '.join(settings.train_seqs)} in "
                        f"{settings.data_root} cannot define the paper's loss: they have {problem}; train "
                        "on sequences with motion on every axis")
    model = VONet(settings.arch, settings.config)
    init_info = _initial_weights(model, settings) if settings.init and not resume else None
    # after the initial weights: the head works in units of this run's training targets
    model.set_target_statistics(torch.as_tensor(mean), torch.as_tensor(np.sqrt(np.diag(cov))))
    model.to(device=device, memory_format=torch.channels_last)  # channels_last: faster convolutions
    # the weights that are validated and saved: the moving average where there is one
    averaged = (AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(settings.ema), use_buffers=True)
                if settings.ema else None)
    kept = averaged.module if averaged is not None else model
    try:
        criterion = training_criterion(settings.loss_weighting, cov).to(device)
    except ValueError as exc:
        raise AvoXaiError(str(exc)) from None
    # the paper's loss is what validation reports (and what the analyses trace) in every run
    criteria = [criterion] if isinstance(criterion, PaperLoss) else [criterion, PaperLoss(cov).to(device)]
    # the axis variances learn 10x faster than the network, so that they settle within the first
    # epochs (at the network's rate a log-variance needs thousands of steps to reach the residual)
    groups = [{"params": list(model.parameters())}]
    if list(criterion.parameters()):
        groups.append({"params": list(criterion.parameters()), "lr": 10 * settings.lr})
    opt = torch.optim.Adam(groups, lr=settings.lr)
    sched = (torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=settings.epochs, eta_min=0.05 * settings.lr)
             if settings.lr_decay else None)
    provenance = {
        "data": settings.data_label, "data_root": settings.data_root, "train_seqs": list(settings.train_seqs),
        "extra_roots": list(settings.extra_roots),
        "n_train_pairs": sampler.n_train_pairs, "n_val_pairs": sampler.n_val_pairs,
        "settings": settings.to_dict(), "init": init_info,
    }
    return _Run(settings=settings, out=out, device=device, spath=state_path(out), progress=progress, t_start=t_start,
                encoder_dtype=encoder_dtype, data=data, sampler=sampler, mean=mean, cov=cov, model=model,
                averaged=averaged, kept=kept, criterion=criterion, criteria=criteria, opt=opt, sched=sched,
                provenance=provenance, flip_rng=np.random.default_rng(settings.seed + 7),
                gray_rng=np.random.default_rng(settings.seed + 11), state=state)


def _initial_weights(model: VONet, settings: TrainSettings) -> dict:
    """Fine-tune: copy the ``settings.init`` checkpoint's weights into ``model``; returns its record."""
    init_ckpt = load_checkpoint(settings.init)
    # another architecture or configuration is an error; another input size is a fine-tune
    load_into(model, init_ckpt, any_input_size=True)
    prov = init_ckpt.provenance
    before = prov.get("settings") or {}
    split = ("seed", "val_fraction", "train_seqs", "data_root", "extra_roots")
    if any(before.get(k, []) != settings.to_dict().get(k, []) for k in split):
        warnings.warn(f"{settings.init} was trained with another validation split (seed, "
                      "val_fraction, train_seqs or data differ): the validation loss of this run "
                      "includes frames that model trained on", stacklevel=4)
    return {"path": str(settings.init), "sha256": init_ckpt.sha256, "epochs": prov.get("epochs"),
            "training_seconds": prov.get("training_seconds"), "settings": prov.get("settings"),
            "init": prov.get("init")}


#: what every training state holds, with the types the trainer reads back
_STATE_FIELDS: dict[str, tuple[type, ...]] = {
    "settings": (dict,), "model": (dict,), "optimizer": (dict,), "epoch": (int,), "best": (int, float),
    "best_epoch": (int,), "since_best": (int,), "history": (list,), "torch_rng": (torch.Tensor,),
}
#: parts that only some runs have (a schedule, a moving average, learned loss weights)
_STATE_OPTIONAL: dict[str, tuple[type, ...]] = {
    "scheduler": (dict, type(None)), "ema": (dict, type(None)), "criterion": (dict, type(None)),
}
_AFRESH = "delete it and start afresh without --resume"
_KIND = {dict: "a dict", list: "a list", int: "an integer", float: "a number", torch.Tensor: "a tensor"}


def _a_kind(value: object) -> str:
    """'a list', 'an int': the type of ``value`` for a message."""
    name = type(value).__name__
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name}"


def read_state(spath: str | os.PathLike) -> dict:
    """The training state in ``spath``, loaded weights-only (tensors and plain values; no code runs).

    Raises :class:`CheckpointError` for a damaged or foreign file."""
    spath = Path(spath)
    try:
        state = torch.load(spath, map_location="cpu", weights_only=True)
    except Exception as err:  # zip, pickle and torch errors alike; weights-only refusals too
        raise CheckpointError(f"{spath} is not a readable training state ({type(err).__name__}: it is damaged "
                              f"or holds objects other than tensors and plain values); {_AFRESH}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{spath} is not an avo-xai training state (it holds {_a_kind(state)}, "
                              f"not a dict); {_AFRESH}")
    missing = [k for k in _STATE_FIELDS if k not in state]
    if missing:
        raise CheckpointError(f"{spath} is not a complete avo-xai training state (no {', '.join(missing)}); "
                              f"{_AFRESH}")
    for key, types in (_STATE_FIELDS | _STATE_OPTIONAL).items():
        value = state.get(key)
        if key in state and (not isinstance(value, types) or isinstance(value, bool) and bool not in types):
            wanted = _KIND[float] if float in types else _KIND[types[0]]
            raise CheckpointError(f"{spath}: '{key}' of the training state is {_a_kind(value)}, not "
                                  f"{wanted}; {_AFRESH}")
    if not all(isinstance(h, dict) and isinstance(h.get("seconds"), (int, float)) for h in state["history"]):
        raise CheckpointError(f"{spath}: the history of the training state is not a list of epoch records; "
                              f"{_AFRESH}")
    return state


def _read_resume_state(settings: TrainSettings, spath: Path) -> dict:
    """The state to resume from; it must exist and have been written with these settings."""
    if not spath.is_file():
        raise AvoXaiError(f"nothing to resume: {spath} does not exist; drop --resume to start afresh")
    state = read_state(spath)
    want = settings.to_dict()
    # a knob added since the state was written counts as unchanged while it keeps its default
    defaults = {f.name: f.default for f in fields(TrainSettings) if f.default is not MISSING}
    added = {k: want[k] for k in want.keys() - state["settings"].keys() if defaults.get(k, MISSING) == want[k]}
    if {**added, **state["settings"]} != want:
        raise AvoXaiError(f"{spath} was written with other settings; resume with the same options "
                          "or drop --resume")
    return state


def _resume(run: _Run, state: dict) -> None:
    """Continue from the state beside the checkpoint: weights, optimiser, schedule, counters, RNG."""
    spath = run.spath
    parts = [("model", run.model, state["model"]), ("criterion", run.criterion, state.get("criterion")),
             ("ema", run.averaged, state.get("ema")), ("optimizer", run.opt, state["optimizer"]),
             ("scheduler", run.sched, state.get("scheduler"))]
    for name, target, saved in parts:
        if target is None or (not saved and name in ("criterion", "scheduler")):
            continue
        try:
            target.load_state_dict(saved)
        except Exception as err:  # missing or misshapen tensors, another optimiser layout
            raise CheckpointError(f"{spath}: the saved {name} does not fit this run ({type(err).__name__}); "
                                  f"{_AFRESH}") from None
    run.start_epoch, run.best, run.best_epoch = state["epoch"], state["best"], state["best_epoch"]
    run.since_best, run.history = state["since_best"], state["history"]
    if run.history:  # seconds count the whole run, across interruptions
        run.t_start -= run.history[-1]["seconds"]
    try:
        torch.set_rng_state(state["torch_rng"])
    except Exception as err:  # not a generator state (another dtype or size)
        raise CheckpointError(f"{spath}: the saved random generator state is unusable ({type(err).__name__}); "
                              f"{_AFRESH}") from None


def _train_epoch(run: _Run, epoch: int) -> float | None:
    """One pass over the training windows; returns the smoothed training loss."""
    settings, model, criterion = run.settings, run.model, run.criterion
    model.train()
    # learned precisions wait until the network reads every axis: started at once, they settle on
    # the first axes it learns (speed, pitch) and the weight leaves yaw before it is learned
    for p in criterion.parameters():
        p.requires_grad_(epoch >= settings.weight_warmup)
    batches = run.sampler.train_batches(settings.seed * 100003 + epoch,
                                        max_len=settings.min_len if epoch < settings.len_warmup else None)
    running = None
    bar = tqdm(batches, desc=f"{settings.arch} epoch {epoch + 1}/{settings.epochs}", unit="batch",
               disable=not run.progress, leave=False)
    for windows in bar:
        flip = run.flip_rng.random(len(windows)) < settings.flip
        gray = run.gray_rng.random(len(windows)) < settings.gray if settings.gray > 0 else None
        camera = ([Photometric.draw(run.gray_rng) if run.gray_rng.random() < settings.photometric else None
                   for _ in windows] if settings.photometric > 0 else None)
        pairs, T = make_batch(run.data, windows, flip if settings.flip > 0 else None, gray, camera)
        pairs, T = pairs.to(run.device), T.to(run.device)
        xi, _ = model(pairs, encoder_dtype=run.encoder_dtype)
        loss = criterion(xi, T).mean()
        if not torch.isfinite(loss):
            raise NumericalError(f"training loss became {float(loss)} at epoch {epoch + 1}; lower --lr "
                                 f"or resume from {run.spath} with other settings")
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        run.opt.step()
        if run.averaged is not None:
            run.averaged.update_parameters(model)
        value = loss.item()
        running = value if running is None else 0.95 * running + 0.05 * value
        bar.set_postfix(loss=f"{running:.3f}")
    bar.close()
    if run.sched is not None:
        run.sched.step()
    return running


def _validate_and_save(run: _Run, epoch: int, running: float | None) -> bool:
    """Validate, keep the best checkpoint, write the resumable state; True when patience ran out."""
    settings, criterion = run.settings, run.criterion
    val, *val_paper = _validate(run.kept, run.criteria, run.data, run.sampler.val_batches())
    run.history.append({"epoch": epoch + 1, "train_loss": running, "val_loss": val,
                        **({"val_paper_loss": val_paper[0]} if val_paper else {}),
                        **({"axis_scales": criterion.axis_scales()} if hasattr(criterion, "axis_scales") else {}),
                        "seconds": round(time.perf_counter() - run.t_start, 1)})
    improved = val < run.best
    if improved:
        run.best, run.best_epoch, run.since_best = val, epoch + 1, 0
        save_checkpoint(run.out, run.kept, run.mean, run.cov, run.provenance | {
            "epochs": epoch + 1, "best_epoch": run.best_epoch, "val_loss": run.best, "history": run.history})
    else:
        run.since_best += 1
    if run.progress:
        tqdm.write(f"epoch {epoch + 1}: train {running:.4f}  val {val:.4f}"
                   + (f" (paper's loss {val_paper[0]:.4f})" if val_paper else "") + ("  (best)" if improved else ""))
    # tensors and plain values only, so that --resume can load it weights-only (the optimiser and
    # schedule hold the learning rate as given, which may be a numpy scalar)
    with atomic_file(run.spath, "wb", kind="training-state", what="training state") as fh:
        torch.save({"format": TRAINING_STATE_FORMAT, "settings": settings.to_dict(), "model": run.model.state_dict(),
                    "optimizer": plain(run.opt.state_dict()),
                    "scheduler": plain(run.sched.state_dict()) if run.sched is not None else None,
                    "ema": run.averaged.state_dict() if run.averaged is not None else None,
                    "criterion": criterion.state_dict(),
                    "epoch": epoch + 1, "best": run.best, "best_epoch": run.best_epoch,
                    "since_best": run.since_best, "history": run.history, "torch_rng": torch.get_rng_state()}, fh)
    return run.since_best >= settings.patience


def _finish(run: _Run, stopped_early: bool) -> TrainResult:
    """Rewrite the best checkpoint with the whole run's record; write the history beside it."""
    if run.best_epoch < 0:
        raise AvoXaiError(f"no epoch was run (the state in {run.spath} is already at epoch {run.start_epoch}); "
                          "raise --epochs to continue")
    # the final provenance records the whole run, not only the epochs up to the best one
    ckpt = load_checkpoint(run.out)
    run.model.load_state_dict(ckpt.state_dict)
    history = run.history
    sha = save_checkpoint(run.out, run.model, run.mean, run.cov, ckpt.provenance | {
        "epochs": len(history), "history": history, "stopped_early": stopped_early,
        "training_seconds": round(time.perf_counter() - run.t_start, 1)})
    with atomic_file(history_path(run.out), kind="training-history", what="training history") as fh:
        json.dump({OUTPUT_KEY: "training-history", "avo_xai_version": __version__, "checkpoint": run.out.name,
                   "history": history}, fh, indent=1)
    return TrainResult(checkpoint=run.out, sha256=sha, epochs_run=len(history), best_epoch=run.best_epoch,
                       best_val_loss=run.best, seconds=time.perf_counter() - run.t_start, history=history,
                       stopped_early=stopped_early)
