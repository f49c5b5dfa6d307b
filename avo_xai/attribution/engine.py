"""Integrated gradients for recurrent VO networks, on captum.

captum integrates; this module supplies the explained function (pair (t-1, t) -> target(xi_t)
with the LSTM state before t held fixed), its inputs (both frames, attributed separately),
baselines and targets. The state travels batch-first through captum's step expansion.
Speed comes from a frozen copy of the network laid out for input gradients (``_frozen``: BatchNorm
folded, channels_last, the path integrated after the affine first convolution, LSTM cells without
weight gradients), a memory-bounded internal batch of a few steps, and freed memory kept in the
process while it runs (``_heap``: no page faults on every step's activations).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from captum.attr import IntegratedGradients

from avo_xai._progress import tqdm
from avo_xai.attribution._frozen import FrozenStep
from avo_xai.attribution._heap import retained_heap
from avo_xai.attribution.baselines import make_baseline
from avo_xai.attribution.context import RecurrentContext, compute_context
from avo_xai.attribution.result import AttributionResult, FrameAttribution
from avo_xai.attribution.targets import make_target
from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.inference.frames import FrameStack
from avo_xai.models.checkpoint import Checkpoint
from avo_xai.models.vonet import VONet

MEMORY_BUDGET_BYTES = 1.25 * 2**30  # activations of one internal batch
# On CPUs a few IG steps a batch beat larger ones (the activations of bigger batches fall out
# of cache; measured with benchmarks/ig_bench.py for the paper model at 192x640: 5 steps a batch
# about 150-275 ms a step, 10 steps no faster, 20 steps about 350-390 ms).
CPU_MAX_BATCH = 5


@dataclass(frozen=True)
class IGSettings:
    target: str = "trans_norm"
    baseline: str = "black"
    steps: int = 50
    internal_batch: int | None = None  # None: as many steps as fit the memory budget
    tolerance: float | None = None  # raise steps (doubling) until completeness <= tolerance
    max_steps: int = 400
    warn_above: float = 0.05  # completeness warning threshold
    compile: bool = False  # torch.compile of the frozen encoder: no faster than eager channels_last
    # on CPUs in our measurements, with a cold compile of about 85 s for the paper model
    seed: int = 0

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def activation_bytes_per_sample(step: FrozenStep, size: tuple[int, int]) -> int:
    """Rough bytes kept for backward per IG step: outputs of every layer after the stem, x2."""
    with torch.no_grad():
        z = step.stem_output(torch.zeros(1, 6, *size))
        total = z.numel()
        x = z.permute(0, 3, 1, 2)
        for conv in step.convs:
            x = conv(x)
            total += x.numel()
    return 2 * 4 * total


def _divisor_at_most(n: int, k: int) -> int:
    """Largest divisor of n that is <= k (equal chunks: one compiled shape)."""
    k = max(1, min(n, k))
    return max(d for d in range(1, k + 1) if n % d == 0)


class SequenceIG:
    """Integrated gradients of one model over frames of one sequence."""

    def __init__(self, model: VONet, checkpoint: Checkpoint, settings: IGSettings = IGSettings(),
                 name: str | None = None) -> None:
        self.model = model.eval()
        self.ckpt = checkpoint
        self.settings = settings
        self.name = name or checkpoint.arch
        self.step = FrozenStep(self.model)
        self.target = make_target(settings.target, checkpoint.target_cov)
        self._features: Callable = self.step.features_from_stem
        if settings.compile:
            self._features = torch.compile(self.step.features_from_stem, dynamic=False)
        self.compiled = settings.compile
        per_sample = activation_bytes_per_sample(self.step, checkpoint.input_size)
        self.auto_batch = max(1, int(MEMORY_BUDGET_BYTES // max(per_sample, 1)))
        if next(self.model.parameters()).device.type == "cpu":
            self.auto_batch = min(self.auto_batch, CPU_MAX_BATCH)
        # the path is integrated in the output space of the affine first convolution (the same
        # straight line as in input space); captum returns the integrated gradient there, and
        # attribute_frame pulls it back to the pixels and multiplies by (input - baseline)
        self._ig = IntegratedGradients(self._forward, multiply_by_inputs=False)

    def _forward(self, z, h, c, T_star, features: Callable | None = None):
        out = self.step.lstm_step((features or self._features)(z), h, c)  # checks the state layout
        return self.target(self.step.decode(out), T_star)

    def explained_function(self, prev, cur, state, T_star=None) -> torch.Tensor:
        """F(x) for one frame (what IG integrates), for checks and notebooks."""
        return self._value(self.step.stem_output(torch.cat([prev, cur], dim=1)), state, T_star)

    def _value(self, z, state, T_star) -> torch.Tensor:
        # eager: a compiled encoder would recompile for this batch size
        with torch.no_grad():
            return self._forward(z, state[0], state[1], T_star, features=self.step.features_from_stem)

    def attribute_frame(self, prev: torch.Tensor, cur: torch.Tensor, state, frame: int,
                        T_star: torch.Tensor | None = None, steps: int | None = None) -> FrameAttribution:
        """IG of one frame: inputs (1, 3, H, W) each, state (h, c) batch-first."""
        with retained_heap():  # no page faults on every step's activations
            return self._attribute_frame(prev, cur, state, frame, T_star, steps)

    def _attribute_frame(self, prev, cur, state, frame, T_star, steps) -> FrameAttribution:
        s = self.settings
        steps = steps or s.steps
        t0 = time.perf_counter()
        bp = make_baseline(s.baseline, prev, seed=s.seed * 1000003 + 2 * frame)
        bc = make_baseline(s.baseline, cur, seed=s.seed * 1000003 + 2 * frame + 1)
        pair, base = torch.cat([prev, cur], dim=1), torch.cat([bp, bc], dim=1)
        z_x, z_b = self.step.stem_output(pair), self.step.stem_output(base)
        f_x, f_b = float(self._value(z_x, state, T_star)), float(self._value(z_b, state, T_star))
        batch = _divisor_at_most(steps, s.internal_batch or self.auto_batch)
        while True:
            grad_z = self._ig.attribute(z_x, baselines=z_b, additional_forward_args=(state[0], state[1], T_star),
                                        n_steps=steps, method="gausslegendre", internal_batch_size=batch)
            attr = ((pair - base) * self.step.stem_input_gradient(grad_z, pair.shape))[0]
            delta = float(attr.double().sum()) - (f_x - f_b)
            result = FrameAttribution(frame=frame, prev=attr[:3].detach().numpy().astype(np.float32),
                                      cur=attr[3:].detach().numpy().astype(np.float32), f_input=f_x,
                                      f_baseline=f_b, delta=delta, steps=steps)
            if not (np.isfinite(result.prev).all() and np.isfinite(result.cur).all()):
                raise NumericalError(f"{self.name}: attribution of frame {frame} holds NaN; try another "
                                     "--baseline or target")
            if s.tolerance is None or result.completeness <= s.tolerance or steps >= s.max_steps:
                break
            steps = min(2 * steps, s.max_steps)
            batch = _divisor_at_most(steps, s.internal_batch or self.auto_batch)
        result.seconds = time.perf_counter() - t0
        return result

    def explain(self, stack: FrameStack, frames: range, context: RecurrentContext | None = None,
                T_star: dict[int, torch.Tensor] | None = None, cache=None,
                progress: bool = True, data_label: str = "") -> AttributionResult:
        """Attribute each frame of ``frames`` (sequence indices; frame 0 has no pair)."""
        s = self.settings
        if frames.start < 1:
            raise AvoXaiError("frame 0 has no previous frame to pair with; start the range at 1 or later")
        if stack.frames.start != 0 or stack.frames.step != 1 or stack.frames.stop < frames.stop:
            raise AvoXaiError("the frame stack must hold consecutive frames from frame 0 through the range "
                              "(recurrent context); load it with range(0, END)")
        if s.target == "loss" and T_star is None:
            raise AvoXaiError(f"target 'loss' needs ground truth, and sequence {stack.sequence.seq} has none; "
                              "choose another --target")
        t0 = time.perf_counter()
        context = context or compute_context(self.model, stack)
        result = AttributionResult(model=self.name, arch=self.ckpt.arch, checkpoint_sha256=self.ckpt.sha256 or "",
                                   seq=stack.sequence.seq, target=s.target, baseline=s.baseline, steps=s.steps,
                                   input_size=tuple(self.ckpt.input_size), context_seconds=context.seconds,
                                   data=data_label)
        with retained_heap():  # across frames too: each frame's first steps would fault again
            for t in tqdm(frames, desc=f"IG {self.name} seq {stack.sequence.seq}", unit="frame",
                          disable=not progress, leave=False):
                t_star = None if T_star is None else T_star[t]
                # the cache key covers the frames 0..t of the stack (pair and recurrent state)
                # and the target's ground truth, so changed input never hits
                fa = cache.get(self, stack, t, t_star) if cache is not None else None
                if fa is None:
                    pair = stack.pairs(t, t + 1)
                    prev = pair[:, :3].contiguous()
                    cur = pair[:, 3:].contiguous()
                    fa = self.attribute_frame(prev, cur, context.state_before(t), t, t_star)
                    if cache is not None:
                        cache.put(self, stack, fa, t_star)
                result.frames.append(fa)
        result.seconds = time.perf_counter() - t0
        message = completeness_warning(self.name, result.frames, s.warn_above)
        if message:
            warnings.warn(message, stacklevel=2)
        return result


def completeness_warning(name: str, frames: list[FrameAttribution], warn_above: float) -> str | None:
    """The warning for frames whose completeness exceeds ``warn_above`` (None if there are none).

    Where F(x) - F(baseline) is near zero the relative error is ill-conditioned, and more steps
    will not fix it; the message says so rather than send the user after a step count.
    """
    bad = [f for f in frames if f.completeness > warn_above]
    if not bad:
        return None
    worst = max(bad, key=lambda f: f.completeness)
    gap = worst.f_input - worst.f_baseline
    typical = float(np.median([abs(f.f_input - f.f_baseline) for f in frames]))
    flat = (f" there the baseline barely changes the output (F(x) - F(baseline) = {gap:.2g}, against a median "
            f"of {typical:.2g}), so the relative error is ill-conditioned;" if abs(gap) < 0.1 * typical else "")
    return (f"{name}: IG completeness above {warn_above:.0%} on {len(bad)} of {len(frames)} frames (worst "
            f"{worst.completeness:.1%} at frame {worst.frame});{flat} raise --steps or pass --tolerance")


def naive_attribution(model: VONet, prev, cur, state, target, baseline_prev, baseline_cur, steps: int,
                      internal_batch: int = 1):
    """captum used the plain way (weights requiring grad, batch of one step, no layout tuning):
    the benchmark's reference (run in float64 with a larger batch, its ground truth)."""
    def forward(p, c_, h, c):
        xi, _ = model.step(torch.cat([p, c_], dim=1), (h, c))
        return target(xi)

    ig = IntegratedGradients(forward)
    return ig.attribute((prev, cur), baselines=(baseline_prev, baseline_cur), additional_forward_args=state,
                        n_steps=steps, internal_batch_size=internal_batch, return_convergence_delta=True)


