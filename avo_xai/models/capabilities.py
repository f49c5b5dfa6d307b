"""Optional capabilities of a VO network, detected on the model as the protocol's optional
members are: a network that has them gets the faster path, one that lacks them the general one,
and no code outside a model's family asks for its type.

- ``frozen_step()``: a frozen copy laid out for input gradients of one step (BatchNorm folded,
  the affine first convolution integrated in its output space): the engine's fast IG path.
- ``encode_pairs(pairs)`` and ``run_features(features, state, keep_states)``: a context pass
  with the per-pair work batched, which may start from a stored state (shards resume there).
- ``export_onnx(path, input_size)`` and ``onnx_xi(session, stack, progress)``: one step as an
  ONNX graph, for forward-only work on onnxruntime.
- ``randomisation_stages()``: the order in which the sanity check's cascade randomises layers.
"""

from __future__ import annotations


def frozen_step(model):
    """The model's frozen step for the fast IG path, or None."""
    make = getattr(model, "frozen_step", None)
    return make() if callable(make) else None


def has_batched_context(model) -> bool:
    """Whether the context pass can batch the per-pair work and start from a stored state."""
    return callable(getattr(model, "encode_pairs", None)) and callable(getattr(model, "run_features", None))


def exports_onnx(model) -> bool:
    return callable(getattr(model, "export_onnx", None)) and callable(getattr(model, "onnx_xi", None))


def randomisation_stages(model):
    """The model's own cascade order, or None (the sanity check falls back to its heuristic)."""
    stages = getattr(model, "randomisation_stages", None)
    return stages() if callable(stages) else None
