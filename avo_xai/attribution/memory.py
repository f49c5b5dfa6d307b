"""Memory attribution: how much of a recurrent VO model's output comes from its state.

:class:`~avo_xai.attribution.engine.SequenceIG` explains frame t as F(prev, cur; s) with the
recurrent state s before t held fixed, so whatever the state contributes never shows in its
maps: a pair of identical frames (no motion visible) can still give a metre of translation.
Here the state is an input too. One integrated-gradients path runs jointly from the baseline
point (base prev, base cur, s_b) to (prev, cur, s), so by completeness

    sum(pair attributions) + sum(memory attributions) = F(x, s) - F(x_b, s_b)

and each frame reports the share of that difference that came from the current pair and the
share that came from memory. ``s_b`` is a zero state (``"zero"``) or the model's own
``initial_state`` (``"start"``: what a fresh sequence or window starts from; for the project's
AVO and DeepVO both are zeros). Where the context holds a ``reference`` (the native output of
the step before, which ``to_xi`` may read, e.g. DeepVO-pytorch's window sum; run_context gives
one to every protocol model but the project's own networks) it belongs to memory as well and
goes to zeros in both cases, which such a model reads as "no step before"; a ``to_xi`` that
ignores it gives it zero attribution. A model without a state (context ``none``) has no memory:
its memory share is 0 by definition.

Every model goes through its own ``preprocess`` / ``step`` / ``to_xi`` (the generic route, the
project's networks included); attributions are w.r.t. images in [0, 1] and the raw state.
"""

from __future__ import annotations

import functools
import inspect
import json
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from captum.attr import IntegratedGradients

from avo_xai._progress import tqdm
from avo_xai.attribution._generic import _batch_bytes
from avo_xai.attribution._heap import retained_heap
from avo_xai.attribution.engine import CPU_MAX_BATCH, _divisor_at_most, memory_budget
from avo_xai.attribution.targets import resolve_target, target_name
from avo_xai.errors import AvoXaiError, NumericalError, ResultError
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import RecurrentContext, run_context
from avo_xai.models.protocol import State, VOModel, device_of, rebuild_state, state_tensors, state_to

STATE_BASELINES = ("zero", "start")
TABLE_COLUMNS = ("model", "frame", "f_input", "f_baseline", "f_memoryless", "pair_sum", "memory_sum",
                 "pair_share", "memory_share", "completeness")
CSV_NAME, INDEX_NAME = "memory.csv", "memory.json"
_FLAT = 1e-12  # |F(x) - F(b)| below this: shares are undefined (NaN)

Baselines = Callable[..., tuple]  # (stack, t[, seed]) -> (base_prev, base_cur), RGB in [0, 1]


def black_baselines(stack: FrameStack, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The project's ``black`` baseline in image space: both frames all zeros in [0, 1]
    (network input -0.5 under the FlowNet convention)."""
    h, w = stack.size
    return torch.zeros(1, 3, h, w), torch.zeros(1, 3, h, w)


black_baselines.name = "black"


def _baseline_label(baselines: Baselines) -> str:
    """What results call a baseline callable: its ``name``, a partial's leading name argument
    (``partial(baseline_images, "blur")``) or ``custom``."""
    name = getattr(baselines, "name", None)
    if name is None and isinstance(baselines, functools.partial) and baselines.args \
            and isinstance(baselines.args[0], str):
        name = baselines.args[0]
    return str(name) if name else "custom"


def _dtype_of(model) -> torch.dtype:
    """The floating dtype of a model's parameters (float32 for a model without any): images and
    baselines are cast to it, so a float64 copy of a model is explained in float64."""
    try:
        return next(p.dtype for p in model.parameters() if p.is_floating_point())
    except (AttributeError, StopIteration):
        return torch.float32


def _takes_seed(fn: Callable) -> bool:
    """Whether a baselines callable takes a ``seed`` that is not bound already."""
    if isinstance(fn, functools.partial) and "seed" in fn.keywords:
        return False
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return "seed" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


@dataclass
class MemoryFrame:
    """Memory attribution of frame t. ``f_input`` = F(x, s), ``f_baseline`` = F(x_b, s_b),
    ``f_memoryless`` = F(x, s_b) (the current pair without memory); ``memory_parts``: the
    attribution sum of each state tensor in order, then the reference where there is one.
    ``prev_map`` / ``cur_map``: the pair's attributions (3, H, W), not saved."""

    frame: int
    f_input: float
    f_baseline: float
    f_memoryless: float
    pair_sum: float
    memory_sum: float
    steps: int
    seconds: float = 0.0
    memory_parts: tuple[float, ...] = ()
    prev_map: np.ndarray | None = field(default=None, repr=False)
    cur_map: np.ndarray | None = field(default=None, repr=False)

    @property
    def gap(self) -> float:
        """F(x, s) - F(x_b, s_b), what the attributions share out."""
        return self.f_input - self.f_baseline

    def _share(self, part: float) -> float:
        return part / self.gap if abs(self.gap) > _FLAT else float("nan")

    @property
    def pair_share(self) -> float:
        return self._share(self.pair_sum)

    @property
    def memory_share(self) -> float:
        return self._share(self.memory_sum)

    @property
    def completeness(self) -> float:
        """|pair_sum + memory_sum - gap| / |gap| (0 is exact)."""
        return abs(self.pair_sum + self.memory_sum - self.gap) / max(abs(self.gap), 1e-30)


@dataclass
class MemoryResult:
    """Memory attribution of one model over a frame range; saved as a CSV of the frames and a
    JSON of the settings (the pair maps stay in memory)."""

    model: str
    arch: str
    checkpoint_sha256: str
    seq: str
    target: str
    baseline: str
    state_baseline: str
    steps: int
    input_size: tuple[int, int]
    frames: list[MemoryFrame] = field(default_factory=list)
    context_seconds: float = 0.0
    seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.frames)

    def frame(self, t: int) -> MemoryFrame:
        for f in self.frames:
            if f.frame == t:
                return f
        raise KeyError(t)

    def table(self) -> pd.DataFrame:
        """One row per frame: the columns of :data:`TABLE_COLUMNS`."""
        rows = [{"model": self.model, "frame": f.frame, "f_input": f.f_input, "f_baseline": f.f_baseline,
                 "f_memoryless": f.f_memoryless, "pair_sum": f.pair_sum, "memory_sum": f.memory_sum,
                 "pair_share": f.pair_share, "memory_share": f.memory_share, "completeness": f.completeness}
                for f in self.frames]
        return pd.DataFrame(rows, columns=list(TABLE_COLUMNS))

    def summary(self) -> dict:
        """Mean shares, completeness median and max, seconds per frame."""
        t = self.table()
        n = max(len(self.frames), 1)
        return {"model": self.model, "frames": len(self.frames), "mean_pair_share": float(t["pair_share"].mean()),
                "mean_memory_share": float(t["memory_share"].mean()),
                "median_completeness": float(t["completeness"].median()), "max_completeness": float(
                    t["completeness"].max()), "seconds_per_frame": sum(f.seconds for f in self.frames) / n}

    def meta(self) -> dict:
        d = asdict(self)
        d.pop("frames")
        d["input_size"] = list(self.input_size)
        return d

    def save(self, folder: str | Path) -> Path:
        """Write ``memory.csv`` (every frame's scalars) and ``memory.json`` (the settings)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for f in self.frames:
            row = {k: getattr(f, k) for k in ("frame", "f_input", "f_baseline", "f_memoryless", "pair_sum",
                                              "memory_sum", "steps", "seconds")}
            row.update({f"memory_part_{k}": v for k, v in enumerate(f.memory_parts)})
            rows.append(row)
        pd.DataFrame(rows).to_csv(folder / CSV_NAME, index=False, float_format="%.17g")
        (folder / INDEX_NAME).write_text(json.dumps(self.meta(), indent=1))
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> MemoryResult:
        """Read a folder written by :meth:`save`; a missing or foreign one is a :class:`ResultError`."""
        folder = Path(folder)
        index, table = folder / INDEX_NAME, folder / CSV_NAME
        if not index.is_file() or not table.is_file():
            raise ResultError(f"{folder} holds no memory attribution ({INDEX_NAME} or {CSV_NAME} missing); "
                              "rerun MemoryAttribution.explain and save the result")
        try:
            meta = json.loads(index.read_text())
            meta["input_size"] = tuple(meta["input_size"])
            df = pd.read_csv(table) if table.stat().st_size else pd.DataFrame()
            parts = sorted((c for c in df.columns if c.startswith("memory_part_")), key=lambda c: int(c[12:]))
            frames = [MemoryFrame(frame=int(r["frame"]), f_input=float(r["f_input"]),
                                  f_baseline=float(r["f_baseline"]), f_memoryless=float(r["f_memoryless"]),
                                  pair_sum=float(r["pair_sum"]), memory_sum=float(r["memory_sum"]),
                                  steps=int(r["steps"]), seconds=float(r["seconds"]),
                                  memory_parts=tuple(float(r[c]) for c in parts if pd.notna(r[c])))
                      for _, r in df.iterrows()]
            return cls(frames=frames, **meta)
        except (ValueError, KeyError, TypeError, AttributeError, RecursionError, pd.errors.ParserError) as err:
            raise ResultError(f"{folder} is not a memory attribution result ({type(err).__name__}); rerun "
                              "MemoryAttribution.explain and save the result") from None

    def _repr_html_(self) -> str:
        s = self.summary()
        return (f"<b>MemoryResult</b> {self.model} ({self.arch}) sequence {self.seq}, {s['frames']} frames, "
                f"target <code>{self.target}</code>, baseline <code>{self.baseline}</code>, state baseline "
                f"<code>{self.state_baseline}</code>, {self.steps} steps; mean pair share "
                f"{s['mean_pair_share']:.3g}, mean memory share {s['mean_memory_share']:.3g}; completeness "
                f"median {s['median_completeness']:.3g}, max {s['max_completeness']:.3g}; {self.seconds:.1f} s"
                + self.table().to_html(index=False, float_format=lambda v: f"{v:.4g}"))


def completeness_message(name: str, frames: list[MemoryFrame], warn_above: float = 0.05) -> str | None:
    """The warning for frames whose completeness exceeds ``warn_above``, leaving out frames where
    the baseline barely changes the output (there the relative error is ill-conditioned and
    shares mean little); None if there are none."""
    typical = float(np.median([abs(f.gap) for f in frames])) if frames else 0.0
    bad = [f for f in frames if f.completeness > warn_above and abs(f.gap) >= 0.1 * typical]
    if not bad:
        return None
    worst = max(bad, key=lambda f: f.completeness)
    return (f"{name}: memory attribution completeness above {warn_above:.0%} on {len(bad)} of {len(frames)} "
            f"frames (worst {worst.completeness:.1%} at frame {worst.frame}); raise steps")


class MemoryAttribution:
    """Integrated gradients of frame t over the pair and the recurrent state together.

    ``model``: any :class:`~avo_xai.models.protocol.VOModel`; ``checkpoint_or_card``: what the
    result records of it (a :class:`~avo_xai.models.checkpoint.Checkpoint` or a
    :class:`~avo_xai.models.protocol.ModelCard`). ``target``: a name or a callable ``(xi (B, 6),
    T_star) -> (B,)``. ``state_baseline``: ``"zero"`` or ``"start"`` (the model's
    ``initial_state``). ``baselines``: a callable ``(stack, t[, seed]) -> (base_prev, base_cur)``
    in [0, 1] image space, (1, 3, H, W) or (3, H, W) each (default :func:`black_baselines`);
    ``seed`` reaches it where it takes one. ``internal_batch``: IG steps per forward (None: as
    many as fit the memory budget).
    """

    def __init__(self, model: VOModel, checkpoint_or_card, target: str | Callable = "trans_norm", steps: int = 50,
                 state_baseline: str = "zero", baselines: Baselines | None = None,
                 internal_batch: int | None = None, seed: int = 0, name: str | None = None) -> None:
        if state_baseline not in STATE_BASELINES:
            raise AvoXaiError(f"unknown state baseline {state_baseline!r}; choose one of {', '.join(STATE_BASELINES)}")
        if int(steps) < 1:
            raise AvoXaiError(f"steps must be at least 1, not {steps}; pass e.g. steps=50")
        if baselines is not None and not callable(baselines):
            raise AvoXaiError(f"baselines must be a callable (stack, t) -> (base_prev, base_cur), not "
                              f"{type(baselines).__name__}")
        self.model = model.eval() if isinstance(model, torch.nn.Module) else model
        self.card = checkpoint_or_card
        self.name = name or getattr(checkpoint_or_card, "arch", None) or "model"
        self.target = resolve_target(target, getattr(checkpoint_or_card, "target_cov", None))
        self.target_label = target_name(target) or "custom"
        self.steps = int(steps)
        self.state_baseline = state_baseline
        self.baselines = baselines or black_baselines
        self.baseline_label = _baseline_label(self.baselines)
        self.internal_batch = internal_batch
        self.seed = int(seed)
        self.device = device_of(self.model)
        self.dtype = _dtype_of(self.model)
        self._ig = IntegratedGradients(self._forward)
        self._template: State = None
        self._n_state = 0
        self._auto_batch: int | None = None

    # -- the explained function --------------------------------------------------------------------
    def _forward(self, prev, cur, *args):
        """target(to_xi(step(pair, state), reference)); ``args``: the state tensors, the
        reference when there is one, then T_star."""
        *memory, T_star = args
        n = self._n_state
        state = rebuild_state(self._template, tuple(memory[:n]))
        reference = memory[n] if len(memory) > n else None
        m = self.model
        pair = torch.cat([m.preprocess(prev), m.preprocess(cur)], dim=1)
        native, _ = m.step(pair, state)
        out = self.target(m.to_xi(native, reference), T_star)
        # every input stays in the graph (a zero term) so that a model that ignores its images or
        # its state gets zero attribution there rather than an autograd error
        anchor = sum(x.reshape(len(x), -1).sum(1) for x in (prev, cur, *memory))
        return out + 0.0 * anchor

    def _value(self, prev, cur, memory: tuple[torch.Tensor, ...], T_star=None) -> float:
        """F at one point: images (1, 3, H, W) in [0, 1], the memory tensors as
        :meth:`attribute_frame` sets them up (the template must be set)."""
        with torch.no_grad():
            return float(self._forward(prev, cur, *memory, T_star)[0])

    # -- baselines ---------------------------------------------------------------------------------
    def _image_baselines(self, stack: FrameStack, t: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.baselines(stack, t, seed=self.seed) if _takes_seed(self.baselines) else self.baselines(stack, t)
        if not (isinstance(out, tuple | list) and len(out) == 2):
            raise AvoXaiError(f"the baseline {self.baseline_label!r} must return (base_prev, base_cur), got "
                              f"{type(out).__name__}")
        result = []
        for b in out:
            b = torch.as_tensor(np.asarray(b) if not isinstance(b, torch.Tensor) else b).to(like)
            b = b[None] if b.ndim == 3 else b
            if b.shape != like.shape:
                raise AvoXaiError(f"the baseline {self.baseline_label!r} gives frames of shape {tuple(b.shape)}, "
                                  f"the model reads {tuple(like.shape)}; return (1, 3, H, W) images at the "
                                  "stack's size")
            result.append(b)
        return result[0], result[1]

    def _state_baseline(self, state: State, pair: torch.Tensor) -> tuple[torch.Tensor, ...]:
        tensors = state_tensors(state)
        if self.state_baseline == "zero" or not tensors:
            return tuple(torch.zeros_like(x) for x in tensors)
        start = self.model.initial_state(1, pair)
        if start is None:  # a step from None starts from zeros (as nn.LSTM reads it)
            return tuple(torch.zeros_like(x) for x in tensors)
        base = state_tensors(start)
        if len(base) != len(tensors) or any(b.shape != x.shape for b, x in zip(base, tensors)):
            raise AvoXaiError(f"{self.name}: initial_state gives tensors of shapes {[tuple(b.shape) for b in base]}, "
                              f"the context's state has {[tuple(x.shape) for x in tensors]}; make them match or "
                              "use state_baseline='zero'")
        return tuple(b.detach().to(x) for b, x in zip(base, tensors))

    def _batch(self, prev, cur, state: State) -> int:
        if self.internal_batch:
            return _divisor_at_most(self.steps, self.internal_batch)
        if self._auto_batch is None:
            pair = torch.cat([self.model.preprocess(prev), self.model.preprocess(cur)], dim=1)
            per_step = _batch_bytes(self.model, pair, state)
            self._auto_batch = max(1, int(memory_budget(self.device) // max(per_step, 1)))
            if self.device.type == "cpu":
                self._auto_batch = min(self._auto_batch, CPU_MAX_BATCH)
        return _divisor_at_most(self.steps, self._auto_batch)

    # -- one frame ---------------------------------------------------------------------------------
    def attribute_frame(self, prev: torch.Tensor, cur: torch.Tensor, base_prev: torch.Tensor,
                        base_cur: torch.Tensor, state: State, frame: int, reference: torch.Tensor | None = None,
                        T_star: torch.Tensor | None = None) -> MemoryFrame:
        """Joint IG of one frame: images and baselines (1, 3, H, W) in [0, 1], the state before
        the step (batch of one, or None) and the reference (1, d) or None."""
        t0 = time.perf_counter()
        pair = torch.cat([self.model.preprocess(prev), self.model.preprocess(cur)], dim=1)
        self._template, tensors = state, tuple(x.detach() for x in state_tensors(state))
        self._n_state = len(tensors)
        memory = tensors + (() if reference is None else (reference.detach(),))
        base_memory = self._state_baseline(state, pair) + (() if reference is None else
                                                          (torch.zeros_like(reference),))
        f_x = self._value(prev, cur, memory, T_star)
        f_b = self._value(base_prev, base_cur, base_memory, T_star)
        f_m = self._value(prev, cur, base_memory, T_star)
        attrs = self._ig.attribute((prev, cur, *memory), baselines=(base_prev, base_cur, *base_memory),
                                   additional_forward_args=(T_star,), n_steps=self.steps, method="gausslegendre",
                                   internal_batch_size=self._batch(prev, cur, state))
        attrs = tuple(a.detach().double().cpu() for a in attrs)
        if not all(torch.isfinite(a).all() for a in attrs):
            raise NumericalError(f"{self.name}: memory attribution of frame {frame} holds NaN; try another "
                                 "baseline or target")
        parts = tuple(float(a.sum()) for a in attrs[2:])
        return MemoryFrame(frame=frame, f_input=f_x, f_baseline=f_b, f_memoryless=f_m,
                           pair_sum=float(attrs[0].sum() + attrs[1].sum()), memory_sum=float(sum(parts)),
                           steps=self.steps, seconds=time.perf_counter() - t0, memory_parts=parts,
                           prev_map=attrs[0][0].float().numpy(), cur_map=attrs[1][0].float().numpy())

    # -- a frame range -----------------------------------------------------------------------------
    def explain(self, stack: FrameStack, frames: range, context: RecurrentContext | None = None,
                T_star: dict[int, torch.Tensor] | None = None, progress: bool = True) -> MemoryResult:
        """Memory attribution of each frame of ``frames`` (sequence indices from 1); ``stack``
        holds frames 0 through the range (the state before t depends on all of them)."""
        if frames.start < 1:
            raise AvoXaiError("frame 0 has no previous frame to pair with; start the range at 1 or later")
        if stack.frames.start != 0 or stack.frames.step != 1 or stack.frames.stop < frames.stop:
            raise AvoXaiError("the frame stack must hold consecutive frames from frame 0 through the range "
                              "(recurrent context); load it with range(0, END)")
        if tuple(stack.size) != tuple(self.model.input_size):
            raise AvoXaiError(f"the frame stack is {stack.size[0]}x{stack.size[1]}, {self.name} reads "
                              f"{self.model.input_size[0]}x{self.model.input_size[1]}; load the stack at "
                              "model.input_size")
        if self.target_label == "loss" and T_star is None:
            raise AvoXaiError(f"target 'loss' needs ground truth, and sequence {stack.sequence.seq} has none; "
                              "choose another target")
        t0 = time.perf_counter()
        context = context or run_context(self.model, stack)
        card = self.card
        result = MemoryResult(model=self.name, arch=str(getattr(card, "arch", self.name)),
                              checkpoint_sha256=getattr(card, "sha256", None) or "", seq=stack.sequence.seq,
                              target=self.target_label, baseline=self.baseline_label,
                              state_baseline=self.state_baseline, steps=self.steps,
                              input_size=tuple(self.model.input_size), context_seconds=context.seconds)
        with retained_heap():
            for t in tqdm(frames, desc=f"memory IG {self.name} seq {stack.sequence.seq}", unit="frame",
                          disable=not progress, leave=False):
                images = stack.images(t - 1, t + 1).to(self.device, self.dtype)
                prev, cur = images[0:1], images[1:2]
                base_prev, base_cur = self._image_baselines(stack, t, prev)
                reference = context.reference_before(t)
                t_star = None if T_star is None else T_star[t].to(self.device)
                result.frames.append(self.attribute_frame(
                    prev, cur, base_prev, base_cur, state_to(context.state_before(t), self.device), t,
                    reference=None if reference is None else reference.to(self.device), T_star=t_star))
        result.seconds = time.perf_counter() - t0
        message = completeness_message(self.name, result.frames)
        if message:
            warnings.warn(message, stacklevel=2)
        return result
