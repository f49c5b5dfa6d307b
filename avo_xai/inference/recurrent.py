"""One forward pass over a sequence that keeps what every frame's step started from.

Frame t is explained as pair (t-1, t) -> xi_t with the state before the step held fixed, and
evaluated by integrating xi. Both need, for every frame, the state before its step, the native
output of the step before it in the same context and the step's own output; this module
computes them once for the whole sequence, never by re-running a prefix per frame. A model's
:class:`~avo_xai.models.protocol.ContextSpec` says where its state starts: the sequence start,
the start of a window of N frames, or nowhere.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from avo_xai._progress import tqdm
from avo_xai.inference.frames import FrameStack
from avo_xai.models.protocol import (
    State,
    VOModel,
    concat_states,
    device_of,
    rebuild_state,
    select_state,
    state_tensors,
)


@dataclass
class RecurrentContext:
    """Per pair k (ending at sequence frame ``first_frame + k + 1``) of a stack that starts at
    the sequence start: the state before the step, the reference native output (the step
    before in the same context; a zero row where there is none, see ``has_reference``), the
    native output and xi."""

    first_frame: int
    state: State  # batch-first, one row per pair
    native: torch.Tensor  # (T, d)
    xi: torch.Tensor  # (T, 6)
    reference: torch.Tensor  # (T, d)
    has_reference: torch.Tensor  # (T,) bool
    seconds: float
    final_state: State = None  # the state after the last step (where the next window starts)

    def _row(self, frame: int) -> int:
        k = frame - self.first_frame - 1
        if k < 0 or k >= len(self.xi):
            raise IndexError(f"frame {frame} is outside the context (frames {self.first_frame + 1}.."
                             f"{self.first_frame + len(self.xi)})")
        return k

    def state_before(self, frame: int) -> State:
        """The state, batch of one, before the step that ends at sequence frame ``frame``."""
        return select_state(self.state, self._row(frame))

    def reference_before(self, frame: int) -> torch.Tensor | None:
        """The native output of the step before ``frame``'s in the same context (1, d), or None."""
        k = self._row(frame)
        return self.reference[k:k + 1] if bool(self.has_reference[k]) else None

    def xi_at(self, frame: int) -> torch.Tensor:
        return self.xi[self._row(frame)]

    def native_at(self, frame: int) -> torch.Tensor:
        return self.native[self._row(frame)]

    # the project's networks keep (h, c); tests and notebooks read them by name
    @property
    def h(self) -> torch.Tensor:
        return self.state[0]

    @property
    def c(self) -> torch.Tensor:
        return self.state[1]


def _model_pairs(model: VOModel, stack: FrameStack, start: int, stop: int, device) -> torch.Tensor:
    return stack.model_pairs(model, start, stop).to(device)


def run_context(model: VOModel, stack: FrameStack, batch: int = 16, progress: bool = False,
                keep_states: bool = True, initial_state: State = None) -> RecurrentContext:
    """Run ``model`` over every pair of ``stack`` (which must start at the sequence start for a
    ``sequence`` context) and keep, per frame, what its step started from (``keep_states=False``:
    xi and the native output only, which is all that evaluation needs).

    ``initial_state`` (the project's networks only): the state before the stack's first pair,
    for a stack that starts later in the sequence (a shard's window; the steps are the same
    one-step LSTM calls as from the start, so the states are those of the whole pass)."""
    from avo_xai.models.capabilities import has_batched_context

    batched = has_batched_context(model)
    if initial_state is not None and not batched:
        raise TypeError("initial_state needs a model with a batched context pass (encode_pairs and run_features)")

    t0 = time.perf_counter()
    n = len(stack.frames)
    device = device_of(model)
    kind = model.context.kind
    with torch.no_grad():
        if batched:  # the per-pair work batched, then the recurrence step by step
            feats = []
            for a in tqdm(range(1, n, batch), desc=f"context {stack.sequence.seq}", unit="batch",
                          disable=not progress, leave=False):
                feats.append(model.encode_pairs(_model_pairs(model, stack, a, min(a + batch, n), device)))
            init = None if initial_state is None else tuple(t.to(device) for t in initial_state)
            out = model.run_features(torch.cat(feats)[None], state=init, keep_states=keep_states)
            native = out.xi[0]
            state: State = out.states(0)
            final = out.final
            reference, has_ref = torch.zeros_like(native), torch.zeros(len(native), dtype=torch.bool)
            xi = native
        elif kind == "sequence":
            native, state, reference, has_ref, xi = _sequence_pass(model, stack, device, progress)
            final = None
        elif kind == "none":
            natives = [model.step(_model_pairs(model, stack, a, min(a + batch, n), device), None)[0]
                       for a in range(1, n, batch)]
            native = torch.cat(natives)
            state, reference = None, torch.zeros_like(native)
            has_ref = torch.zeros(len(native), dtype=torch.bool)
            xi = model.to_xi(native, None)
            final = None
        else:
            native, state, reference, has_ref, xi = _window_pass(model, stack, device, batch, progress)
            final = None
    return RecurrentContext(first_frame=stack.frames.start, state=state, native=native, xi=xi, reference=reference,
                            has_reference=has_ref, seconds=time.perf_counter() - t0, final_state=final)


def _stack_states(states: list[State]) -> State:
    """Per-pair states as one batch; a None state (a step that starts from the module's own
    default) becomes zeros shaped like the others, as nn.LSTM reads None."""
    template = next((st for st in states if st is not None), None)
    if template is None:
        return None
    zeros = rebuild_state(template, tuple(torch.zeros_like(t) for t in state_tensors(template)))
    return concat_states([zeros if st is None else st for st in states])


def _sequence_pass(model: VOModel, stack: FrameStack, device, progress: bool):
    """A generic recurrent model: one pair at a time from the sequence start."""
    n = len(stack.frames)
    first = _model_pairs(model, stack, 1, 2, device)
    state = model.initial_state(1, first)
    states, natives, xis, refs = [], [], [], []
    previous = None
    for k in tqdm(range(1, n), desc="context", unit="pair", disable=not progress, leave=False):
        pair = first if k == 1 else _model_pairs(model, stack, k, k + 1, device)
        states.append(state)
        native, state = model.step(pair, state)
        xis.append(model.to_xi(native, previous))
        refs.append(previous)
        natives.append(native)
        previous = native
    native = torch.cat(natives)
    has_ref = torch.tensor([r is not None for r in refs])
    reference = torch.cat([torch.zeros_like(natives[0]) if r is None else r for r in refs])
    return native, _stack_states(states), reference, has_ref, torch.cat(xis)


def _window_pass(model: VOModel, stack: FrameStack, device, batch: int, progress: bool):
    """Windows of ``model.context.window`` frames from a fresh state, the window of frame t ending
    at t; windows of one length run together, one step of all of them at a time."""
    n = len(stack.frames)
    spec = model.context
    rows: dict[int, tuple] = {}
    frames = list(range(1, n))
    groups: dict[int, list[int]] = {}
    for t in frames:
        groups.setdefault(t - spec.first_frame(t), []).append(t)  # steps in frame t's window
    bar = tqdm(total=len(frames), desc="context (windows)", unit="frame", disable=not progress, leave=False)
    for steps, ts in groups.items():
        for a in range(0, len(ts), batch):
            chunk = ts[a:a + batch]
            starts = [t - steps for t in chunk]
            pair0 = torch.cat([_model_pairs(model, stack, s + 1, s + 2, device) for s in starts])
            state = model.initial_state(len(chunk), pair0)
            previous = None
            for j in range(steps):
                pair = pair0 if j == 0 else torch.cat(
                    [_model_pairs(model, stack, s + 1 + j, s + 2 + j, device) for s in starts])
                if j == steps - 1:
                    before, reference = state, previous
                native, state = model.step(pair, state)
                if j < steps - 1:
                    previous = native
            xi = model.to_xi(native, reference)
            for i, t in enumerate(chunk):
                rows[t] = (select_state(before, i), native[i:i + 1], xi[i:i + 1],
                           None if reference is None else reference[i:i + 1])
            bar.update(len(chunk))
    bar.close()
    ordered = [rows[t] for t in frames]
    native = torch.cat([r[1] for r in ordered])
    has_ref = torch.tensor([r[3] is not None for r in ordered])
    reference = torch.cat([torch.zeros_like(r[1]) if r[3] is None else r[3] for r in ordered])
    return native, _stack_states([r[0] for r in ordered]), reference, has_ref, torch.cat([r[2] for r in ordered])
