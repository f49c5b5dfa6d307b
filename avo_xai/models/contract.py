"""Check that a model keeps the protocol's contract, once, on a probe input, before any work.

A user's module is code avo-xai did not write: a step that detaches, a state without its batch
dimension or an xi of the wrong shape would otherwise surface as a traceback deep inside
captum, after the context pass has run. :func:`check_contract` runs one step (and a second one
from the state it returned) on seeded images, at batch 1 and 2, and names what is wrong and the
fix; a frame the model does not read is a warning, not a breach. The same probe gives a
fingerprint of what the model computes (its outputs and gradients), which keys its cached
results: a model is code, and its file's hash does not see the modules it imports or which
factory built it.
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from avo_xai.errors import CheckpointError
from avo_xai.models.protocol import State, VOModel, state_tensors

#: the largest input a model may ask for (pixels), so that a typo does not allocate gigabytes
MAX_INPUT_PIXELS = 4096 * 2048
MIN_INPUT_SIDE = 8
#: the probe's seed: the same images for every model and every run
PROBE_SEED = 20261218
FIX = "see 'Explaining your own model' in the README"
#: what to do about a weights file whose values no training writes
DAMAGED = "the file is damaged or was edited; restore it from where it came from, or use another checkpoint"
_PREPROCESS_CUTS = ("preprocess cuts the autograd graph: the step reads the pair, but no gradient reaches the "
                    "images through preprocess (it detaches, runs under no_grad, goes through numpy or rounds); "
                    "attribution flows through preprocess: keep it in differentiable torch operations")


@dataclass(frozen=True)
class ContractReport:
    """What the probe found: the fingerprint of the model's outputs and input gradients."""

    fingerprint: str
    stateful: bool
    #: the frames of the pair ("t-1", "t") whose gradient is missing or zero: their maps are zero
    unread_frames: tuple[str, ...] = ()


def check_input_size(size, who: str) -> tuple[int, int]:
    """(H, W) as two ints within what avo-xai can hold, else a one-line error."""
    try:
        h, w = (int(v) for v in size)
        if (h, w) != tuple(size):
            raise ValueError
    except (TypeError, ValueError):
        raise CheckpointError(f"{who}: input_size {size!r} is not two integers (H, W); {FIX}") from None
    if h < MIN_INPUT_SIDE or w < MIN_INPUT_SIDE or h * w > MAX_INPUT_PIXELS:
        raise CheckpointError(f"{who}: input_size {h}x{w} is outside what avo-xai attributes (each side at least "
                              f"{MIN_INPUT_SIDE} and at most {MAX_INPUT_PIXELS:,} pixels in all); give the size the "
                              "network was trained at")
    return h, w


def check_target_cov(cov, who: str) -> np.ndarray | None:
    """A model's ``target_cov``: None, or a finite symmetric positive-definite 6x6 matrix."""
    if cov is None:
        return None
    try:
        arr = np.asarray(cov.detach().cpu() if isinstance(cov, torch.Tensor) else cov, dtype=np.float64)
    except (TypeError, ValueError):
        raise CheckpointError(f"{who}: target_cov is a {type(cov).__name__}, not a 6x6 matrix of numbers (the "
                              "covariance of the training targets); fix it or drop it") from None
    if arr.shape != (6, 6):
        raise CheckpointError(f"{who}: target_cov has shape {arr.shape}, not (6, 6) (the covariance of the se(3) "
                              "training targets, translation first); fix it or drop it")
    if not np.isfinite(arr).all() or not np.allclose(arr, arr.T, rtol=1e-6, atol=1e-12):
        raise CheckpointError(f"{who}: target_cov is not a finite symmetric matrix; give the covariance of the "
                              "training targets")
    if np.linalg.eigvalsh(arr).min() <= 0:
        raise CheckpointError(f"{who}: target_cov is not positive definite (smallest eigenvalue "
                              f"{np.linalg.eigvalsh(arr).min():.3g}), so the loss would not be a loss; give the "
                              "covariance of the training targets")
    return arr


#: the BatchNorm buffers whose values every training run keeps finite (the variance not negative)
BATCHNORM_STATISTICS = ("running_mean", "running_var")


def check_batchnorm_statistics(state: Mapping[str, object], where: str, fix: str) -> None:
    """BatchNorm running statistics of a state_dict (keys ``LAYER.running_mean`` and
    ``LAYER.running_var``): finite, and the variance not negative, else a one-line error naming
    ``where`` (the file), the layer and ``fix``. Eval mode divides by sqrt(running_var + eps): a
    NaN, or a variance below -eps, makes every output NaN, which would surface only after
    attribution, as NaN maps; no training writes a negative variance at all."""
    for key, value in state.items():
        layer, _, stat = str(key).rpartition(".")
        if stat not in BATCHNORM_STATISTICS or not isinstance(value, torch.Tensor) or not value.is_floating_point():
            continue
        flat = value.detach().reshape(-1)
        bad = ~torch.isfinite(flat)
        if bool(bad.any()):
            channel = int(bad.nonzero()[0])
            raise CheckpointError(f"{where}: BatchNorm layer {layer or key} has a NaN or infinite {stat} (channel "
                                  f"{channel} of {flat.numel()}), which makes the network's outputs NaN; {fix}")
        if stat == "running_var" and bool((flat < 0).any()):
            channel = int((flat < 0).nonzero()[0])
            raise CheckpointError(f"{where}: BatchNorm layer {layer or key} has a negative running_var "
                                  f"({float(flat[channel]):.3g} in channel {channel} of {flat.numel()}), which no "
                                  "training writes (a variance is not negative; eval mode divides by its square "
                                  f"root); {fix}")


def _check_weights(model, who: str) -> None:
    if not isinstance(model, torch.nn.Module):
        return
    check_batchnorm_statistics(dict(model.named_buffers()), who,
                               "fix the weights the factory loads (or load an undamaged copy)")
    for name, p in model.named_parameters():
        if p.is_meta:
            raise CheckpointError(f"{who}: weight {name} is on the meta device (no values); load real weights in "
                                  "the factory")
        if p.is_floating_point() and p.dtype != torch.float32:
            raise CheckpointError(f"{who}: weight {name} is {str(p.dtype).removeprefix('torch.')}; avo-xai "
                                  "attributes in float32: return model.float() from the factory")


def _state_problem(state: State, batch: int) -> str | None:
    if state is None:
        return None
    if isinstance(state, dict) or not isinstance(state, (torch.Tensor, tuple, list)):
        return f"a {type(state).__name__} (give None, a tensor or a tuple of tensors)"
    for k, t in enumerate(state_tensors(state)):
        if not isinstance(t, torch.Tensor):
            return f"part {k} is a {type(t).__name__}, not a tensor"
        if not t.is_floating_point():
            return f"part {k} is {str(t.dtype).removeprefix('torch.')}, not floating point"
        if t.dim() == 0 or t.shape[0] != batch:
            return (f"part {k} has shape {tuple(t.shape)} for a batch of {batch}: the batch must be its first "
                    "dimension")
    return None


def _shapes(state: State) -> list[tuple[int, ...]]:
    return [tuple(t.shape) for t in state_tensors(state)]


def _xi_problem(xi, batch: int) -> str | None:
    if not isinstance(xi, torch.Tensor):
        return f"a {type(xi).__name__}, not a torch tensor"
    if not xi.is_floating_point():
        return f"of dtype {str(xi.dtype).removeprefix('torch.')}, not floating point"
    if tuple(xi.shape) != (batch, 6):
        return f"of shape {tuple(xi.shape)} for a batch of {batch}, not ({batch}, 6)"
    if not torch.isfinite(xi).all():
        return "not finite (NaN or inf)"
    return None


def _run_step(model: VOModel, pair, state, who: str, batch: int):
    try:
        out = model.step(pair, state)
    except CheckpointError:
        raise
    except Exception as err:
        raise CheckpointError(f"{who}: step(pair, state) failed on a probe pair of shape {tuple(pair.shape)} "
                              f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}); {FIX}") from None
    if not (isinstance(out, tuple) and len(out) == 2):
        got = f"{len(out)} values" if isinstance(out, tuple) else f"a {type(out).__name__}"
        raise CheckpointError(f"{who}: step must return (xi, state), and it returned {got}; {FIX}")
    native, new_state = out
    problem = _state_problem(new_state, batch)
    if problem:
        raise CheckpointError(f"{who}: the state that step returned: {problem}; {FIX}")
    return native, new_state


def check_contract(model: VOModel, who: str) -> ContractReport:
    """Run the probe; raise a one-line :class:`CheckpointError` for the first broken rule (what
    would make results wrong or impossible: shapes, dtypes, NaN, a cut graph, batch rows that
    mix). A frame that xi has no gradient w.r.t. is not one: a model that ignores a frame, or
    estimates from its state alone, is what the lag and input-dependence checks diagnose, so it
    gets a warning naming the frame (its maps there are zero) and ``unread_frames`` says which."""
    h, w = check_input_size(model.input_size, who)
    _check_weights(model, who)
    device = next((p.device for p in model.parameters()), torch.device("cpu")) if isinstance(
        model, torch.nn.Module) else torch.device("cpu")
    gen = torch.Generator().manual_seed(PROBE_SEED)
    images = torch.rand(2, 2, 3, h, w, generator=gen).to(device)  # (frame pair, batch, ...)
    rows, unread = [], []
    for batch in (1, 2):
        prev = images[0, :batch].clone().requires_grad_(True)
        cur = images[1, :batch].clone().requires_grad_(True)
        with torch.enable_grad():
            try:
                inputs = (model.preprocess(prev), model.preprocess(cur))
                pair = torch.cat(inputs, dim=1)
            except Exception as err:
                raise CheckpointError(f"{who}: preprocess failed on RGB images in [0, 1] of shape "
                                      f"{tuple(prev.shape)} ({type(err).__name__}); {FIX}") from None
            if tuple(pair.shape) != (batch, 6, h, w):
                raise CheckpointError(f"{who}: preprocess turned (N, 3, {h}, {w}) images into "
                                      f"{tuple(pair.shape[:1]) + (pair.shape[1] // 2,) + tuple(pair.shape[2:])}; "
                                      "it must keep their shape")
            if not all(isinstance(x, torch.Tensor) and x.requires_grad for x in inputs):
                raise CheckpointError(f"{who}: {_PREPROCESS_CUTS}")
            state = model.initial_state(batch, pair)
            problem = _state_problem(state, batch)
            if problem:
                raise CheckpointError(f"{who}: the state that initial_state(batch, like) returned: {problem}; {FIX}")
            native, state1 = _run_step(model, pair, state, who, batch)
            xi = model.to_xi(native, None)
            problem = _xi_problem(xi, batch)
            if problem:
                raise CheckpointError(f"{who}: xi (step's output through to_xi) is {problem}; it must be a float "
                                      f"tensor (B, 6): translation in metres, then rotation in radians; {FIX}")
            if state is not None and state1 is not None and _shapes(state) != _shapes(state1):
                raise CheckpointError(f"{who}: the state changed shape in one step ({_shapes(state)} to "
                                      f"{_shapes(state1)}); a state keeps its shape from step to step")
            if model.context.kind != "none" and state1 is not None:
                native2, state2 = _run_step(model, pair.detach(), state1, who, batch)
                if _shapes(state2) != _shapes(state1):
                    raise CheckpointError(f"{who}: the state changed shape in its second step ({_shapes(state1)} "
                                          f"to {_shapes(state2)}); a state keeps its shape from step to step")
            if not xi.requires_grad:
                raise CheckpointError(f"{who}: xi does not depend on the input pair differentiably (step detaches, "
                                      "runs under no_grad, or ignores the pair and has no weights); attribution "
                                      "needs gradients")
            # the gradient at the network's input tells a frame the step ignores (a warning: the
            # analyses are built to find such models) from one that preprocess cut off (an error)
            own = tuple(x for x in inputs if x is not prev and x is not cur)
            grads = torch.autograd.grad(xi.sum(), (prev, cur, *own), allow_unused=True)
        raw, at_input = grads[:2], dict(zip(map(id, own), grads[2:]))
        unread = []
        for k, g in enumerate(raw):
            frame = "t-1" if k == 0 else "t"
            if g is not None and not torch.isfinite(g).all():
                raise CheckpointError(f"{who}: xi has a NaN or infinite gradient w.r.t. frame {frame} of the pair; "
                                      "attribution would be NaN: check the step's operations (sqrt or log of zero, "
                                      "division)")
            if g is None or float(g.abs().sum()) == 0.0:
                g_input = at_input.get(id(inputs[k]))
                if g_input is not None and float(g_input.abs().sum()) != 0.0:
                    raise CheckpointError(f"{who}: {_PREPROCESS_CUTS}")
                unread.append(frame)
        rows.append((xi.detach().double().cpu().numpy(),
                     [(torch.zeros_like(x) if g is None else g).detach().double().cpu().numpy()
                      for x, g in zip((prev, cur), raw)]))
    (xi1, g1), (xi2, _) = rows
    if not np.allclose(xi2[:1], xi1, rtol=1e-3, atol=1e-5):
        raise CheckpointError(f"{who}: the first row of a batch of two differs from the same pair alone "
                              f"(xi {xi2[0].round(5).tolist()} against {xi1[0].round(5).tolist()}); batch rows must "
                              "not interact (attribution batches the steps of the path)")
    unread = tuple(unread)  # of the batch of two (the rows do not mix: as of the batch of one)
    if unread:
        warnings.warn(unread_frames_warning(who, unread), stacklevel=2)
    return ContractReport(fingerprint=_fingerprint(xi1, g1), stateful=model.context.kind != "none",
                          unread_frames=unread)


def unread_frames_warning(who: str, unread: tuple[str, ...]) -> str:
    """The one-line warning for a model whose xi has no (or a zero) gradient w.r.t. ``unread``
    frames of its pair: it is analysed, and its maps of those frames are zero."""
    if len(unread) == 2:
        return (f"{who}: xi has no gradient w.r.t. either frame of the pair (the estimate depends only on the "
                "state or the weights); its attribution maps of both frames will be zero (the lag and memory "
                "checks show what it reads)")
    frame = unread[0]
    return (f"{who}: xi has no gradient w.r.t. frame {frame} of the pair (the step does not read it); its "
            f"attribution maps of frame {frame} will be zero")


def _fingerprint(xi: np.ndarray, grads: list[np.ndarray]) -> str:
    """sha256 of the probe's outputs and per-channel gradient sums at 4 significant digits
    (float rounding between runs rarely crosses a digit; when it does the cache misses, never
    serves a stale entry)."""
    values = list(xi.ravel()) + [v for g in grads for v in g.sum(axis=(0, 2, 3))] + [
        float(np.abs(g).sum()) for g in grads]
    text = " ".join(np.format_float_scientific(float(v), precision=3) for v in values)
    return hashlib.sha256(text.encode()).hexdigest()
