"""The function an attribution explains, written once.

For frame t of a sequence that is the model's target for the pair (t-1, t), stepped from the
recurrent state before t (held fixed) and turned into xi against the step before in the same
context: F(prev, cur) = target(to_xi(step(preprocess(prev) | preprocess(cur), s), reference), T*).
Every explanation in avo-xai integrates or perturbs this one object: the engine's generic path,
the memory attribution (where the state itself becomes an input), the attribution over the
last K pairs (:attr:`ExplainedFunction.steps` > 1: the images of K + 1 frames stepped from the
state before the window) and the faithfulness curves.

Conventions, once: inputs are images in [0, 1] (every model's own ``preprocess`` maps them to its
network input), baselines are images in [0, 1] too, the batch is the first dimension of every
input and the held state is expanded to it. The module also holds what every explanation
shares: the internal batch of IG steps sized from a memory budget, the range check of a frame
stack and the completeness warning.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from avo_xai.errors import AvoXaiError
from avo_xai.models.protocol import State, VOModel, device_of, rebuild_state, state_tensors

MEMORY_BUDGET_BYTES = 1.25 * 2**30  # activations of one internal batch
# On CPUs a few IG steps a batch beat larger ones: the activations of bigger batches fall out of
# cache (benchmarks/ig_bench.py; docs/performance.md)
CPU_MAX_BATCH = 5


def _rows(t: torch.Tensor | None, batch: int) -> torch.Tensor | None:
    """A batch-1 tensor repeated to ``batch`` rows (kept as it is when it has them already)."""
    if t is None or t.shape[0] == batch:
        return t
    return t.expand(batch, *t.shape[1:]).contiguous()


@dataclass
class ExplainedFunction:
    """F of one frame for a batch of inputs: ``steps + 1`` images (B, 3, H, W) in [0, 1], oldest
    first (with ``separate_pairs``, the two images of every step, 2 * ``steps``, so that each
    pair is attributed on its own), then optionally the state tensors (and the reference, where
    there is one) that replace the held ``state`` and ``reference`` (the memory attribution
    integrates over them).

    ``state`` is the state before the first step, batch of one (None for a model without one);
    ``reference`` the native output of the step before it in the same context (1, d) or None;
    ``t_star`` the ground truth of the last step (1, 4, 4) for targets that need it. With
    ``anchor``, every input stays in the graph as a zero term, so that an input the model ignores
    gets zero attribution rather than an autograd error."""

    model: VOModel
    target: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor]
    state: State = None
    reference: torch.Tensor | None = None
    t_star: torch.Tensor | None = None
    steps: int = 1
    anchor: bool = False
    separate_pairs: bool = False  # each step's two images are inputs of their own (2 * steps images)

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise AvoXaiError(f"an explained function steps through at least one pair, not {self.steps}")
        self._n_state = len(state_tensors(self.state))
        self._device = device_of(self.model)
        self.gradient_evaluations = 0  # rows evaluated with gradients flowing to an input

    @property
    def n_images(self) -> int:
        return 2 * self.steps if self.separate_pairs else self.steps + 1

    def memory(self) -> tuple[torch.Tensor, ...]:
        """The held state tensors and reference, detached: the memory inputs of a joint path."""
        held = tuple(x.detach() for x in state_tensors(self.state))
        return held + (() if self.reference is None else (self.reference.detach(),))

    def __call__(self, *inputs: torch.Tensor) -> torch.Tensor:
        inputs = tuple(v.to(self._device) for v in inputs)  # no copy where they are there already
        images, memory = inputs[:self.n_images], inputs[self.n_images:]
        if len(images) != self.n_images:
            raise AvoXaiError(f"the explained function takes {self.n_images} images, got {len(images)}")
        batch = len(images[0])
        if torch.is_grad_enabled() and any(v.requires_grad for v in inputs):
            self.gradient_evaluations += batch
        if memory:
            state = rebuild_state(self.state, tuple(memory[:self._n_state]))
            reference = memory[self._n_state] if len(memory) > self._n_state else None
        else:
            state = rebuild_state(self.state, tuple(_rows(x, batch) for x in state_tensors(self.state)))
            reference = _rows(self.reference, batch)
        m = self.model
        x = [m.preprocess(im) for im in images]
        previous = reference
        for k in range(self.steps):
            pair = torch.cat([x[2 * k], x[2 * k + 1]] if self.separate_pairs else [x[k], x[k + 1]], dim=1)
            native, state = m.step(pair, state)
            xi = m.to_xi(native, previous)
            previous = native
        out = self.target(xi, _rows(self.t_star, batch))
        if self.anchor:
            out = out + 0.0 * sum(v.reshape(len(v), -1).sum(1) for v in inputs)
        return out

    def value(self, *inputs: torch.Tensor) -> float:
        """F at one point (a batch of one), without gradients."""
        with torch.no_grad():
            return float(self(*inputs)[0])

    def values(self, *inputs: torch.Tensor, batch: int = 16) -> np.ndarray:
        """F of N points (inputs with N rows), ``batch`` at a time, without gradients: (N,) float64."""
        n = len(inputs[0])
        out = []
        with torch.no_grad():
            for k in range(0, n, batch):
                f = self(*(v[k:k + batch] for v in inputs))
                if not isinstance(f, torch.Tensor) or f.shape != (min(batch, n - k),):
                    raise AvoXaiError("the target must return one value per input, shape (B,)")
                out.append(f.detach().cpu().double().numpy())
        return np.concatenate(out) if out else np.zeros(0)


# -- what every explanation shares ----------------------------------------------------------------

def divisor_at_most(n: int, k: int) -> int:
    """Largest divisor of n that is <= k (equal chunks: one compiled shape)."""
    k = max(1, min(n, k))
    return max(d for d in range(1, k + 1) if n % d == 0)


def memory_budget(device: torch.device) -> float:
    """Bytes one internal batch of IG steps may hold: a fixed share of the CPU's memory, or
    half of what the GPU has free."""
    if device.type == "cuda":
        free, _total = torch.cuda.mem_get_info(device)
        return 0.5 * free
    return MEMORY_BUDGET_BYTES


def step_bytes(model: VOModel, pair: torch.Tensor, state: State) -> int:
    """Bytes of every module output for one example of one step, doubled for backward."""
    total = 0

    def count(_module, _inputs, output):
        nonlocal total
        for t in output if isinstance(output, tuple) else (output,):
            if isinstance(t, torch.Tensor):
                total += t.numel() * t.element_size()

    modules = [m for m in model.modules() if not list(m.children())] if isinstance(model, torch.nn.Module) else []
    handles = [m.register_forward_hook(count) for m in modules]
    try:
        with torch.no_grad():
            model.step(pair, state)
    finally:
        for h in handles:
            h.remove()
    return 2 * max(total, pair.numel() * pair.element_size())


def steps_per_batch(per_step_bytes: int, device: torch.device, override: int | None = None) -> int:
    """How many IG steps (examples) one forward may take: ``override``, else as many as fit the
    memory budget of ``device`` (at most :data:`CPU_MAX_BATCH` on a CPU)."""
    if override:
        return int(override)
    n = max(1, int(memory_budget(device) // max(per_step_bytes, 1)))
    return min(n, CPU_MAX_BATCH) if device.type == "cpu" else n


def check_frames(stack, frames: range, context=None, input_size: Sequence[int] | None = None,
                 needs_ground_truth: bool = False, window: int = 1) -> None:
    """The frames an explanation may take from ``stack``: each with its previous frame (and the
    ``window - 1`` before it), a stack of consecutive frames from frame 0 (or a shard's window
    with its context and hash seed), at the model's input size; one-line errors otherwise."""
    if frames.start < window:
        raise AvoXaiError(f"frame {frames.start} has no {'previous frame' if window == 1 else f'{window} frames before it'}"
                          f" to pair with; start the range at {window} or later")
    if stack.frames.step != 1 or stack.frames.stop < frames.stop or stack.frames.start > frames.start - window:
        raise AvoXaiError("the frame stack must hold consecutive frames from frame 0 through the range "
                          "(recurrent context); load it with range(0, END)")
    if stack.frames.start != 0 and (context is None or stack.hash_seed is None):
        raise AvoXaiError("a frame stack that starts after frame 0 needs the recurrent context at its start "
                          "and the hash seed of the frames before it (a shard window); load it with "
                          "range(0, END)")
    if input_size is not None and tuple(stack.size) != tuple(input_size):
        raise AvoXaiError(f"the frame stack is {stack.size[0]}x{stack.size[1]}, the model reads "
                          f"{input_size[0]}x{input_size[1]}; load the stack at model.input_size")
    if needs_ground_truth:
        raise AvoXaiError(f"target 'loss' needs ground truth, and sequence {stack.sequence.seq} has none; "
                          "choose another --target")


def completeness_warning(name: str, frames: Sequence, warn_above: float, what: str = "IG",
                         tolerance: float | None = None) -> str | None:
    """The warning for frames (with ``completeness``, ``f_input``, ``f_baseline``) whose
    completeness exceeds ``warn_above``, or None. Where F(x) - F(baseline) is near zero the
    relative error is ill-conditioned and more steps will not fix it; the message says so
    rather than send the user after a step count. ``tolerance``: the run's ``--tolerance``
    (the fix is then a smaller one or more ``--max-steps``, not ``--tolerance`` itself)."""
    bad = [f for f in frames if f.completeness > warn_above]
    if not bad:
        return None
    worst = max(bad, key=lambda f: f.completeness)
    gap = worst.f_input - worst.f_baseline
    typical = float(np.median([abs(f.f_input - f.f_baseline) for f in frames]))
    fix = ("raise --steps or pass --tolerance" if tolerance is None
           else f"lower --tolerance (now {tolerance:g}) or raise --max-steps")
    flat = (f" there the baseline barely changes the output (F(x) - F(baseline) = {gap:.2g}, against a median "
            f"of {typical:.2g}), so the relative error is ill-conditioned;" if abs(gap) < 0.1 * typical else "")
    return (f"{name}: {what} completeness above {warn_above:.0%} on {len(bad)} of {len(frames)} frames (worst "
            f"{worst.completeness:.1%} at frame {worst.frame});{flat} {fix}")
