"""Integrated gradients of any :class:`~avo_xai.models.protocol.VOModel` on captum.

The project's own networks take the frozen fast path (``_frozen``); every other model comes
here. The explained function for frame t is the same: images (t-1, t) in [0, 1] through the
model's own ``preprocess``, one ``step`` from the state before t (held fixed), ``to_xi`` against
the step before in the same context, then the target. Attribution is w.r.t. the images in
[0, 1], so maps of different models share units.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from captum.attr import IntegratedGradients

from avo_xai.models.protocol import State, VOModel, rebuild_state, state_tensors


def _batch_bytes(model: VOModel, pair: torch.Tensor, state: State) -> int:
    """Bytes of every module output for one example, doubled for backward: the internal
    batch of IG steps is sized from it."""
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


class GenericStep:
    """The explained function of a protocol model and its IG, for one frame at a time."""

    def __init__(self, model: VOModel, target: Callable) -> None:
        self.model = model
        self.target = target
        self._template: State = None
        self._ig = IntegratedGradients(self._forward)

    def _forward(self, prev, cur, *args):
        *tensors, reference, T_star = args
        pair = torch.cat([self.model.preprocess(prev), self.model.preprocess(cur)], dim=1)
        native, _ = self.model.step(pair, rebuild_state(self._template, tuple(tensors)))
        if reference is not None:
            reference = reference.expand(len(native), -1)
        return self.target(self.model.to_xi(native, reference), T_star)

    def forward_for(self, state: State) -> Callable:
        """The explained function ``(prev, cur, *args) -> (B,)`` for a frame whose state is
        ``state`` (args from :meth:`args`), for captum methods."""
        self._template = state
        return self._forward

    @staticmethod
    def args(state: State, reference, T_star) -> tuple:
        return (*state_tensors(state), reference, T_star)

    def value(self, prev: torch.Tensor, cur: torch.Tensor, state: State, reference, T_star) -> float:
        self._template = state
        with torch.no_grad():
            return float(self._forward(prev, cur, *state_tensors(state), reference, T_star))

    def bytes_per_step(self, prev: torch.Tensor, cur: torch.Tensor, state: State) -> int:
        pair = torch.cat([self.model.preprocess(prev), self.model.preprocess(cur)], dim=1)
        return _batch_bytes(self.model, pair, state)

    def attribute(self, prev, cur, base_prev, base_cur, state: State, reference, T_star, steps: int,
                  batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """IG of both images (1, 3, H, W) each, Gauss-Legendre, ``batch`` steps at a time."""
        self._template = state
        args = (*state_tensors(state), reference, T_star)
        a_prev, a_cur = self._ig.attribute((prev, cur), baselines=(base_prev, base_cur), additional_forward_args=args,
                                           n_steps=steps, method="gausslegendre", internal_batch_size=batch)
        return a_prev, a_cur
