"""The model protocol: what avo-xai needs of a VO network, and nothing more.

A VO network maps a pair of frames (t-1, t) and a recurrent state to a pose and a new state.
The engine, the context pass, evaluation and the analyses use only the members below, so any
network that has them can be explained: the project's AVO and DeepVO (:class:`VONet`), a
DeepVO-pytorch checkpoint (:mod:`avo_xai.models.deepvo_pytorch`) or a user's own module
(:func:`as_vo_model`, ``--models python:FILE.py``).

Conventions every model meets through the protocol:

- frames reach ``preprocess`` as float RGB in [0, 1], (N, 3, H, W) at ``input_size`` (avo-xai
  reads, converts gray to RGB and resizes); ``preprocess`` maps them to the network's input and
  must be differentiable (attribution flows through it);
- ``step`` takes a pair (B, 6, H, W), frames t-1 and t stacked on channels after ``preprocess``,
  and the state before the step; a state is None, a tensor or a tuple of tensors, each with the
  batch first (attribution repeats and splits inputs along dim 0);
- ``to_xi`` turns the native output of a step into avo-xai's se(3) xi (B, 6): translation in
  metres first, then rotation in radians, the motion from frame t-1 to frame t, so that targets,
  metrics and trajectories mean the same for every model. ``reference`` is the native output of
  the step before in the same context (None at the start of a sequence or window), for networks
  whose output is relative to a window's first frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch

State = Any  # None, a tensor or a tuple of tensors, batch first
ContextKind = Literal["sequence", "window", "none"]


@dataclass(frozen=True)
class ContextSpec:
    """How a model's recurrent state before frame t is built.

    ``sequence``: one pass from the sequence start (AVO, DeepVO here); ``window``: from a zero
    state at frame t - window + 1 (DeepVO-pytorch's test-time windows); ``none``: no state.
    """

    kind: ContextKind = "sequence"
    window: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("sequence", "window", "none"):
            raise ValueError(f"unknown context kind {self.kind!r}; choose sequence, window or none")
        if self.kind == "window" and (self.window is None or self.window < 2):
            raise ValueError("a window context needs window >= 2 frames")

    def first_frame(self, frame: int) -> int:
        """The frame the state of ``frame``'s step starts from (its window or the sequence start)."""
        return max(0, frame - self.window + 1) if self.kind == "window" else 0


@runtime_checkable
class VOModel(Protocol):
    """The members avo-xai uses; see the module docstring for the conventions."""

    input_size: tuple[int, int]
    context: ContextSpec

    def preprocess(self, images: torch.Tensor) -> torch.Tensor: ...

    def initial_state(self, batch: int, like: torch.Tensor) -> State: ...

    def step(self, pair: torch.Tensor, state: State) -> tuple[torch.Tensor, State]: ...

    def to_xi(self, native: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor: ...


def default_preprocess(images: torch.Tensor) -> torch.Tensor:
    """The FlowNet convention: RGB in [0, 1] minus 0.5."""
    return images - 0.5


def state_tensors(state: State) -> tuple[torch.Tensor, ...]:
    """The tensors of a state, in order (a state is None, a tensor or a tuple of tensors)."""
    if state is None:
        return ()
    if isinstance(state, torch.Tensor):
        return (state,)
    return tuple(state)


def rebuild_state(template: State, tensors: tuple[torch.Tensor, ...]) -> State:
    """The inverse of :func:`state_tensors` for a state shaped like ``template``."""
    if template is None:
        return None
    if isinstance(template, torch.Tensor):
        return tensors[0]
    return type(template)(tensors) if isinstance(template, tuple) else tuple(tensors)


def select_state(state: State, index: int | slice) -> State:
    """Rows ``index`` of every tensor of a batch-first state."""
    if state is None:
        return None
    sel = slice(index, index + 1) if isinstance(index, int) else index
    return rebuild_state(state, tuple(t[sel] for t in state_tensors(state)))


def state_to(state: State, device: torch.device | str) -> State:
    """Every tensor of ``state`` on ``device``."""
    return rebuild_state(state, tuple(t.to(device) for t in state_tensors(state)))


def device_of(model) -> torch.device:
    """Where a model's parameters live (the CPU for a model without any)."""
    try:
        return next(model.parameters()).device
    except (AttributeError, StopIteration):
        return torch.device("cpu")


def concat_states(states: list[State]) -> State:
    """Batch-first states of one shape stacked along the batch."""
    if not states or states[0] is None:
        return None
    columns = zip(*(state_tensors(s) for s in states), strict=True)
    return rebuild_state(states[0], tuple(torch.cat(col) for col in columns))


class ModuleAdapter(torch.nn.Module):
    """A user's ``nn.Module`` with the protocol's optional members filled in by their defaults.

    Required of the module: ``input_size`` (H, W) and ``step(pair, state) -> (xi, state)``.
    Optional, with defaults: ``preprocess`` (RGB in [0, 1] minus 0.5), ``initial_state(batch,
    like)`` (None: the module's step accepts None), ``context`` (a :class:`ContextSpec`, or
    ``"sequence"`` / ``"none"``; default: ``sequence``), ``to_xi(native, reference)`` (identity:
    the module returns xi already).
    """

    def __init__(self, module: torch.nn.Module, name: str = "model", anchor_pair: bool = False) -> None:
        super().__init__()
        self.module = module
        self.name = name
        #: keep the pair in the autograd graph as a zero term of the output (see :func:`anchored`)
        self.anchor_pair = anchor_pair
        size = getattr(module, "input_size", None)
        try:
            size = tuple(size)
        except TypeError:
            raise TypeError(f"{name} has no input_size (H, W) attribute") from None
        if len(size) != 2:
            raise TypeError(f"{name} has no input_size (H, W) attribute")
        try:
            self.input_size = (int(size[0]), int(size[1]))
        except (TypeError, ValueError):  # kept as given: the contract check names it
            self.input_size = size
        if not callable(getattr(module, "step", None)):
            raise TypeError(f"{name} has no step(pair, state) method")
        context = getattr(module, "context", ContextSpec("sequence"))
        self.context = ContextSpec(context) if isinstance(context, str) else context
        if not isinstance(self.context, ContextSpec):
            raise TypeError(f"{name}.context must be a ContextSpec or 'sequence', 'window' or 'none'")
        self._preprocess: Callable = getattr(module, "preprocess", default_preprocess)
        self._initial_state = getattr(module, "initial_state", None)
        self._to_xi = getattr(module, "to_xi", None)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        return self._preprocess(images)

    def initial_state(self, batch: int, like: torch.Tensor) -> State:
        if self.context.kind == "none" or self._initial_state is None:
            return None
        return self._initial_state(batch, like)

    def step(self, pair: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        out = self.module.step(pair, state)
        if not (isinstance(out, tuple) and len(out) == 2):
            from avo_xai.errors import CheckpointError

            got = f"{len(out)} values" if isinstance(out, tuple) else f"a {type(out).__name__}"
            raise CheckpointError(f"{self.name}: step must return (xi, state), and it returned {got}; see "
                                  "'Explaining your own model' in the README")
        native, state = out
        if self.anchor_pair and isinstance(native, torch.Tensor) and native.is_floating_point() and (
                native.dim() >= 1 and native.shape[0] == pair.shape[0]):
            # one pixel of the pair, times zero, per row: both frames get an exact zero gradient
            native = native + 0.0 * pair[:, :1, :1, :1].reshape(-1, *[1] * (native.dim() - 1)).to(native.dtype)
        return native, state

    def to_xi(self, native: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        return native if self._to_xi is None else self._to_xi(native, reference)

    def trajectory(self, xi: np.ndarray, natives: np.ndarray, start: np.ndarray) -> np.ndarray | None:
        """The module's own pose composition, if it defines one (else None: integrate xi)."""
        own = getattr(self.module, "trajectory", None)
        return None if own is None else own(xi, natives, start)


def anchored(model: VOModel, name: str = "model") -> VOModel:
    """``model`` with its pair kept in the autograd graph, for a model whose output does not
    depend on the pair (a state-only recurrent model): its gradients w.r.t. the frames are then
    zeros instead of missing, so that attribution, which asks autograd for them, gives zero maps
    rather than an error. A model that implements the whole protocol is adapted for it."""
    adapter = model if isinstance(model, ModuleAdapter) else ModuleAdapter(model, name)
    adapter.anchor_pair = True
    return adapter


def as_vo_model(module: torch.nn.Module, name: str = "model") -> VOModel:
    """``module`` itself where it implements the whole protocol, else a :class:`ModuleAdapter`."""
    if isinstance(module, VOModel) and isinstance(getattr(module, "context", None), ContextSpec):
        return module
    return ModuleAdapter(module, name)


@dataclass
class ModelCard:
    """What results record about a model that is not an avo-xai checkpoint: its kind, source
    file and hash, input size and, where known, the covariance of its training targets (the
    ``loss`` target needs one). avo-xai checkpoints carry the same fields (:class:`Checkpoint`)."""

    kind: str  # "deepvo-pytorch", "python"
    arch: str
    path: Any  # Path | None
    sha256: str | None
    input_size: tuple[int, int]
    target_cov: np.ndarray | None = None
    provenance: dict | None = None

    @property
    def label(self) -> str:
        return f"{self.kind}:{self.arch}"

    @property
    def config_name(self) -> str:
        return f"{self.input_size[0]}x{self.input_size[1]}"
