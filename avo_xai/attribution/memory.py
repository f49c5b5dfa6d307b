"""Memory attribution: how much of a recurrent VO model's output comes from its state.

:class:`~avo_xai.attribution.engine.SequenceExplainer` explains frame t as F(prev, cur; s) with the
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

A model that offers a frozen step (the ``frozen_step`` capability: avo-xai's own networks, which
keep no reference) is integrated on it, as the saliency engine is (:class:`FrozenJointPath`):
BatchNorm folded, channels_last, the pair's path taken after the affine first convolution, the
LSTM cells without weight gradients; the same values to float32 rounding. Every other model
goes through its own ``preprocess`` / ``step`` / ``to_xi`` (the generic route). Attributions
are w.r.t. images in [0, 1] and the raw state either way.
"""

from __future__ import annotations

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
from avo_xai.attribution._heap import retained_heap
from avo_xai.attribution.baselines import baseline_images, baseline_name
from avo_xai.attribution.explained import (
    ExplainedFunction,
    check_frames,
    completeness_warning,
    divisor_at_most,
    step_bytes,
    steps_per_batch,
)
from avo_xai.attribution.quadrature import gauss_legendre
from avo_xai.attribution.targets import resolve_target, target_name
from avo_xai.errors import AvoXaiError, NumericalError, ResultError
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import RecurrentContext, run_context
from avo_xai.models.capabilities import frozen_step
from avo_xai.models.protocol import State, VOModel, device_of, state_tensors, state_to

STATE_BASELINES = ("zero", "start")
TABLE_COLUMNS = ("model", "frame", "f_input", "f_baseline", "f_memoryless", "f_pairless", "pair_sum", "memory_sum",
                 "pair_share", "memory_share", "pair_effect_share", "memory_effect_share", "completeness")
CSV_NAME, INDEX_NAME = "memory.csv", "memory.json"
_FLAT = 1e-12  # |F(x) - F(b)| below this: shares are undefined (NaN)

def _dtype_of(model) -> torch.dtype:
    """The floating dtype of a model's parameters (float32 for a model without any): images and
    baselines are cast to it, so a float64 copy of a model is explained in float64."""
    try:
        return next(p.dtype for p in model.parameters() if p.is_floating_point())
    except (AttributeError, StopIteration):
        return torch.float32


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
    f_pairless: float = float("nan")  # F(x_b, s): the baseline pair with the real state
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
    def pair_effect_share(self) -> float:
        """By intervention: the change when the pair alone is replaced, F(x, s) - F(x_b, s), of the gap."""
        return self._share(self.f_input - self.f_pairless)

    @property
    def memory_effect_share(self) -> float:
        """By intervention: the change when the state alone is replaced, F(x, s) - F(x, s_b), of the gap."""
        return self._share(self.f_input - self.f_memoryless)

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
                 "f_memoryless": f.f_memoryless, "f_pairless": f.f_pairless, "pair_sum": f.pair_sum,
                 "memory_sum": f.memory_sum, "pair_share": f.pair_share, "memory_share": f.memory_share,
                 "pair_effect_share": f.pair_effect_share, "memory_effect_share": f.memory_effect_share,
                 "completeness": f.completeness} for f in self.frames]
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
            row = {k: getattr(f, k) for k in ("frame", "f_input", "f_baseline", "f_memoryless", "f_pairless", "pair_sum",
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
                                  f_baseline=float(r["f_baseline"]), f_memoryless=float(r["f_memoryless"]), f_pairless=float(r["f_pairless"]),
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


def state_baseline(model: VOModel, kind: str, state: State, pair: torch.Tensor,
                   name: str = "model") -> tuple[torch.Tensor, ...]:
    """The baseline of each tensor of ``state`` (a batch of one): zeros (``"zero"``) or the
    model's ``initial_state`` for ``pair`` (``"start"``). The memory check and the lag profile
    both start their joint paths here, so their memory parts are of the same baseline."""
    if kind not in STATE_BASELINES:
        raise AvoXaiError(f"unknown state baseline {kind!r}; choose one of {', '.join(STATE_BASELINES)}")
    tensors = state_tensors(state)
    if kind == "zero" or not tensors:
        return tuple(torch.zeros_like(x) for x in tensors)
    start = model.initial_state(1, pair)
    if start is None:  # a step from None starts from zeros (as nn.LSTM reads it)
        return tuple(torch.zeros_like(x) for x in tensors)
    base = state_tensors(start)
    if len(base) != len(tensors) or any(b.shape != x.shape for b, x in zip(base, tensors)):
        raise AvoXaiError(f"{name}: initial_state gives tensors of shapes {[tuple(b.shape) for b in base]}, "
                          f"the context's state has {[tuple(x.shape) for x in tensors]}; make them match or "
                          "use state_baseline='zero'")
    return tuple(b.detach().to(x) for b, x in zip(base, tensors))


class FrozenJointPath:
    """Joint IG over K consecutive pairs and the state before the first of them on a model's
    frozen step (:mod:`avo_xai.models.vonet.frozen`): F is the target of the last step's xi,
    the pairs stepped in turn from the state. Each pair's straight path in input space is a
    straight path after the affine first convolution, so it is integrated there and the summed
    gradient pulled back to the pair once; the state is integrated as it is. The rule is
    captum's Gauss-Legendre, as on the generic route.

    ``step``: the model's frozen step; ``target``: a resolved target ``(xi, T_star) -> (B,)``."""

    def __init__(self, step, target: Callable) -> None:
        self.step = step
        self.target = target

    @staticmethod
    def available(model, reference) -> bool:
        """Whether ``model`` has a frozen step this path can use (and no reference to integrate)."""
        return reference is None and callable(getattr(model, "frozen_step", None))

    def bytes_per_step(self, size: tuple[int, int], pairs: int, device) -> int:
        return pairs * self.step.bytes_per_sample(size, device)

    def _f(self, zs, h, c, t_star):
        # the encoder does not depend on the state: all pairs in one batch (fuller convolutions,
        # 1.5-2.5x on the lag profile's nine pairs), then the LSTM steps in turn
        features = self.step.features_from_stem(torch.cat(zs)) if len(zs) > 1 else self.step.features_from_stem(zs[0])
        out = None
        for f in features.chunk(len(zs)):
            out, h, c = self.step.lstm_cells(f, h, c)
        rows = len(zs[0])
        return self.target(self.step.decode(out), None if t_star is None else t_star.expand(rows, *t_star.shape[1:]))

    def stem(self, model, prev: torch.Tensor, cur: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pair (1, 6, H, W) in the network's input space and its stem output."""
        pair = torch.cat([model.preprocess(prev), model.preprocess(cur)], dim=1)
        return pair, self.step.stem_output(pair)

    def value(self, zs, state, t_star=None) -> float:
        """F at one point: stem outputs of the pairs (oldest first) and the state before them."""
        with torch.no_grad():
            return float(self._f(zs, state[0], state[1], t_star)[0])

    def attribute(self, pairs, base_pairs, zs, base_zs, state, base_state, t_star, steps: int,
                  batch: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The attributions (float64, on the CPU) of every pair (1, 6, H, W), oldest first, and of
        each state tensor, from the baselines: ``pairs`` in the network's input space, ``zs``
        their stem outputs."""
        alphas, weights = gauss_legendre(steps)
        grad_z = [torch.zeros_like(z) for z in zs]
        grad_s = [torch.zeros_like(s) for s in state]
        for k in range(0, steps, batch):
            def column(v, like):
                return torch.as_tensor(v, dtype=like.dtype, device=like.device).view(-1, *[1] * (like.dim() - 1))

            a = alphas[k:k + batch]
            zz = [(zb + column(a, z) * (z - zb)).requires_grad_(True) for z, zb in zip(zs, base_zs)]
            ss = [(sb + column(a, s) * (s - sb)).requires_grad_(True) for s, sb in zip(state, base_state)]
            grads = torch.autograd.grad(self._f(zz, ss[0], ss[1], t_star).sum(), zz + ss)
            w = weights[k:k + batch]
            for total, g in zip(grad_z + grad_s, grads):
                total += (column(w, g) * g).sum(0, keepdim=True)
        pair_attrs = [((p - pb) * self.step.stem_input_gradient(g, p.shape)).detach().double().cpu()
                      for p, pb, g in zip(pairs, base_pairs, grad_z)]
        state_attrs = [((s - sb) * g).detach().double().cpu() for s, sb, g in zip(state, base_state, grad_s)]
        return pair_attrs, state_attrs


class MemoryAttribution:
    """Integrated gradients of frame t over the pair and the recurrent state together.

    ``model``: any :class:`~avo_xai.models.protocol.VOModel`; ``checkpoint_or_card``: what the
    result records of it (a :class:`~avo_xai.models.vonet.checkpoint.Checkpoint` or a
    :class:`~avo_xai.models.protocol.ModelCard`). ``target``: a name or a callable ``(xi (B, 6),
    T_star) -> (B,)``. ``state_baseline``: ``"zero"`` or ``"start"`` (the model's
    ``initial_state``). ``baseline``: what :class:`~avo_xai.attribution.engine.AttributionSettings`
    takes (a name, a motion baseline, a tensor or a callable ``(image, seed) -> image``; images
    in [0, 1]). ``internal_batch``: IG steps per forward (None: as many as fit the memory budget).
    ``frozen``: integrate on the model's frozen step where it offers one (the default), or always
    on the generic route (False: what the frozen path is checked and timed against).
    """

    def __init__(self, model: VOModel, checkpoint_or_card, target: str | Callable = "trans_norm", steps: int = 50,
                 state_baseline: str = "zero", baseline="black", internal_batch: int | None = None, seed: int = 0,
                 name: str | None = None, frozen: bool = True) -> None:
        if state_baseline not in STATE_BASELINES:
            raise AvoXaiError(f"unknown state baseline {state_baseline!r}; choose one of {', '.join(STATE_BASELINES)}")
        if int(steps) < 1:
            raise AvoXaiError(f"steps must be at least 1, not {steps}; pass e.g. steps=50")
        self.model = model.eval() if isinstance(model, torch.nn.Module) else model
        self.card = checkpoint_or_card
        self.name = name or getattr(checkpoint_or_card, "arch", None) or "model"
        self.target = resolve_target(target, getattr(checkpoint_or_card, "target_cov", None))
        self.target_label = target_name(target) or "custom"
        self.steps = int(steps)
        self.state_baseline = state_baseline
        self.baseline = baseline
        self.baseline_label = baseline_name(baseline) or "custom"
        self.internal_batch = internal_batch
        self.seed = int(seed)
        self.device = device_of(self.model)
        self.dtype = _dtype_of(self.model)
        self._auto_batch: int | None = None
        self.frozen = bool(frozen)
        self._path: FrozenJointPath | None = None

    # -- baselines ---------------------------------------------------------------------------------
    def _image_baselines(self, stack: FrameStack, t: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = []
        for b in baseline_images(self.baseline, stack, t, self.seed):
            b = torch.as_tensor(b).to(like)
            if b.shape != like.shape:
                raise AvoXaiError(f"the baseline {self.baseline_label!r} gives frames of shape {tuple(b.shape)}, "
                                  f"the model reads {tuple(like.shape)}; return (1, 3, H, W) images at the "
                                  "stack's size")
            out.append(b)
        return out[0], out[1]

    def _state_baseline(self, state: State, pair: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return state_baseline(self.model, self.state_baseline, state, pair, self.name)

    def _batch(self, pair, state: State) -> int:
        if self._auto_batch is None:
            self._auto_batch = steps_per_batch(step_bytes(self.model, pair, state), self.device, self.internal_batch)
        return divisor_at_most(self.steps, self._auto_batch)

    # -- one frame ---------------------------------------------------------------------------------
    def attribute_frame(self, prev: torch.Tensor, cur: torch.Tensor, base_prev: torch.Tensor,
                        base_cur: torch.Tensor, state: State, frame: int, reference: torch.Tensor | None = None,
                        T_star: torch.Tensor | None = None) -> MemoryFrame:
        """Joint IG of one frame: images and baselines (1, 3, H, W) in [0, 1], the state before
        the step (batch of one, or None) and the reference (1, d) or None."""
        t0 = time.perf_counter()
        if self.frozen and FrozenJointPath.available(self.model, reference):
            return self._attribute_frozen(prev, cur, base_prev, base_cur, state, frame, T_star, t0)
        pair = torch.cat([self.model.preprocess(prev), self.model.preprocess(cur)], dim=1)
        fn = ExplainedFunction(self.model, self.target, state=state, reference=reference, t_star=T_star, anchor=True)
        memory = fn.memory()
        base_memory = self._state_baseline(state, pair) + (() if reference is None else
                                                          (torch.zeros_like(reference),))
        f_x = fn.value(prev, cur, *memory)
        f_b = fn.value(base_prev, base_cur, *base_memory)
        f_m = fn.value(prev, cur, *base_memory)
        f_p = fn.value(base_prev, base_cur, *memory)
        attrs = IntegratedGradients(fn).attribute((prev, cur, *memory), baselines=(base_prev, base_cur, *base_memory),
                                                  n_steps=self.steps, method="gausslegendre",
                                                  internal_batch_size=self._batch(pair, state))
        attrs = tuple(a.detach().double().cpu() for a in attrs)
        if not all(torch.isfinite(a).all() for a in attrs):
            raise NumericalError(f"{self.name}: memory attribution of frame {frame} holds NaN; try another "
                                 "baseline or target")
        parts = tuple(float(a.sum()) for a in attrs[2:])
        return MemoryFrame(frame=frame, f_input=f_x, f_baseline=f_b, f_memoryless=f_m, f_pairless=f_p,
                           pair_sum=float(attrs[0].sum() + attrs[1].sum()), memory_sum=float(sum(parts)),
                           steps=self.steps, seconds=time.perf_counter() - t0, memory_parts=parts,
                           prev_map=attrs[0][0].float().numpy(), cur_map=attrs[1][0].float().numpy())

    def frozen_path(self) -> FrozenJointPath:
        """The joint path on the model's frozen step (made once)."""
        if self._path is None:
            self._path = FrozenJointPath(frozen_step(self.model), self.target)
        return self._path

    def _attribute_frozen(self, prev, cur, base_prev, base_cur, state, frame, T_star, t0) -> MemoryFrame:
        path = self.frozen_path()
        (pair, z), (base, z_b) = path.stem(self.model, prev, cur), path.stem(self.model, base_prev, base_cur)
        memory = tuple(x.detach() for x in state_tensors(state))
        base_memory = self._state_baseline(state, pair)
        f_x, f_b = path.value([z], memory, T_star), path.value([z_b], base_memory, T_star)
        f_m, f_p = path.value([z], base_memory, T_star), path.value([z_b], memory, T_star)
        if self._auto_batch is None:
            self._auto_batch = steps_per_batch(path.bytes_per_step(tuple(prev.shape[-2:]), 1, self.device), self.device,
                                               self.internal_batch)
        (attr,), parts_t = path.attribute([pair], [base], [z], [z_b], memory, base_memory, T_star, self.steps,
                                          self._auto_batch)
        if not (torch.isfinite(attr).all() and all(torch.isfinite(a).all() for a in parts_t)):
            raise NumericalError(f"{self.name}: memory attribution of frame {frame} holds NaN; try another "
                                 "baseline or target")
        parts = tuple(float(a.sum()) for a in parts_t)
        return MemoryFrame(frame=frame, f_input=f_x, f_baseline=f_b, f_memoryless=f_m, f_pairless=f_p,
                           pair_sum=float(attr[:, :3].sum() + attr[:, 3:].sum()), memory_sum=float(sum(parts)),
                           steps=self.steps, seconds=time.perf_counter() - t0, memory_parts=parts,
                           prev_map=attr[0, :3].float().numpy(), cur_map=attr[0, 3:].float().numpy())

    # -- a frame range -----------------------------------------------------------------------------
    def explain(self, stack: FrameStack, frames: range, context: RecurrentContext | None = None,
                T_star: dict[int, torch.Tensor] | None = None, progress: bool = True) -> MemoryResult:
        """Memory attribution of each frame of ``frames`` (sequence indices from 1); ``stack``
        holds frames 0 through the range (the state before t depends on all of them)."""
        check_frames(stack, frames, context, input_size=self.model.input_size,
                     needs_ground_truth=self.target_label == "loss" and T_star is None)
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
        message = completeness_warning(self.name, result.frames, 0.05, what="memory attribution")
        if message:
            warnings.warn(message, stacklevel=2)
        return result
