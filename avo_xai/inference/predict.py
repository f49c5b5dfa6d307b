"""Run a VO model over a frame range: per-pair xi and the integrated trajectory.

Any :class:`~avo_xai.models.protocol.VOModel` runs on ``torch`` (the context pass of
:mod:`avo_xai.inference.recurrent`); the project's own networks also on ``onnxruntime`` (the
exported step graph, one pair at a time), which is the faster of the two on CPUs for
forward-only work. A model with its own pose composition (``trajectory``, as DeepVO-pytorch's
test script composes its windows) gives its trajectory that way; every other one integrates xi.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.geometry import integrate_xi
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.protocol import VOModel
from avo_xai.models.capabilities import exports_onnx

BACKENDS = ("torch", "onnxruntime")


@dataclass
class SequencePrediction:
    """xi[k] is the increment from frame frames[k] to frames[k+1]; poses[k] the pose of frames[k]."""

    seq: str
    frames: range
    xi: np.ndarray  # (N-1, 6)
    poses: np.ndarray  # (N, 4, 4) camera to world, starting at the start pose
    backend: str
    seconds: float


def _torch_xi(model: VOModel, stack: FrameStack, batch: int, progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """xi and the native outputs of every pair (one context pass, no per-frame states kept)."""
    ctx = run_context(model, stack, batch=batch, progress=progress, keep_states=False)
    return ctx.xi.detach().cpu().double().numpy(), ctx.native.detach().cpu().double().numpy()


def _own_trajectory(model, own, xi: np.ndarray, natives, start: np.ndarray) -> np.ndarray | None:
    """A model's own pose composition, checked: (N+1, 4, 4) or (N+1, 3, 4) finite poses, or None."""
    who = getattr(model, "name", None) or getattr(model, "arch", None) or type(model).__name__
    try:
        poses = own(xi, natives, start)
        if poses is None:
            return None
        poses = np.asarray(poses, dtype=np.float64)
    except Exception as err:
        raise AvoXaiError(f"{who}: its trajectory(xi, natives, start) failed or returned no array of poses "
                          f"({type(err).__name__}); return (N+1, 4, 4) poses, or None to integrate xi") from None
    n = len(xi) + 1
    if poses.shape not in ((n, 4, 4), (n, 3, 4)):
        raise AvoXaiError(f"{who}: its trajectory() returned an array of shape {poses.shape}, not ({n}, 4, 4) for "
                          f"{len(xi)} steps; return one pose a frame, or None to integrate xi")
    if not np.isfinite(poses).all():
        raise NumericalError(f"{who}: its trajectory() returned poses that are not finite (NaN or inf); fix the "
                             "model's composition, or return None to integrate xi")
    if poses.shape[1] == 3:
        poses = np.concatenate([poses, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (n, 1, 1))], axis=1)
    return poses


def model_trajectory(model: VOModel, xi: np.ndarray, natives: np.ndarray | None,
                     start: np.ndarray | None) -> np.ndarray:
    """(N+1, 4, 4) float64 poses of N steps from ``start``: the model's own pose composition
    (``trajectory``, checked) where it has one and the native outputs are known, else the
    integral of exp(xi). Every trajectory avo-xai builds from a model's steps comes from here,
    so that two commands give the same drive for the same outputs."""
    xi = np.asarray(xi, dtype=np.float64)
    start = np.eye(4) if start is None else np.asarray(start, dtype=np.float64)
    own = getattr(model, "trajectory", None)
    poses = _own_trajectory(model, own, xi, natives, start) if own is not None and natives is not None else None
    return integrate_xi(xi, start=start) if poses is None else poses


def predict_sequence(model: VOModel, stack: FrameStack, backend: str = "torch",
                     onnx_path: str | Path | None = None, start_pose: np.ndarray | None = None,
                     batch: int = 16, progress: bool = True) -> SequencePrediction:
    """Run ``model`` over the frames of ``stack`` (the LSTM starts from a zero state)."""
    if backend not in BACKENDS:
        raise AvoXaiError(f"unknown backend {backend!r}; choose {' or '.join(BACKENDS)}")
    if len(stack.frames) < 2:
        raise AvoXaiError(f"frames {stack.frames.start}:{stack.frames.stop} of sequence {stack.sequence.seq} "
                          "give no pair; a range needs at least two frames")
    t0 = time.perf_counter()
    model.eval()
    natives = None
    if backend == "onnxruntime" and not exports_onnx(model):
        backend = "torch"  # a model without an ONNX step runs on torch; the prediction records this
    if backend == "torch":
        xi, natives = _torch_xi(model, stack, batch, progress)
    else:
        from avo_xai.models.onnx_cache import onnx_session

        if onnx_path is None:
            raise AvoXaiError("the onnxruntime backend needs an exported model (avo-xai export)")
        xi = model.onnx_xi(onnx_session(onnx_path), stack, progress)
    if not np.all(np.isfinite(xi)):
        bad = int(np.argmax(~np.isfinite(xi).all(axis=1)))
        raise NumericalError(f"{getattr(model, 'arch', 'the model')} produced NaN at frame {stack.frames[bad + 1]} of sequence "
                             f"{stack.sequence.seq}; check the checkpoint and the input images")
    poses = model_trajectory(model, xi, natives, start_pose)
    return SequencePrediction(seq=stack.sequence.seq, frames=stack.frames, xi=xi, poses=poses,
                              backend=backend, seconds=time.perf_counter() - t0)
