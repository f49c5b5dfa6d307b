"""The explained function of one frame, forward only, on onnxruntime: the pair forward of the
faithfulness curves, which evaluate a few hundred perturbed pairs a frame without gradients.
onnxruntime runs the small networks' step faster than torch eager on a CPU
(benchmarks/results/forward_bench_small_b64_*.json); the value is the same function as
:class:`~avo_xai.attribution.explained.ExplainedFunction` (to about 1e-7)."""

from __future__ import annotations

import numpy as np
import torch

from avo_xai.models.protocol import state_tensors


def onnx_pair_session(model, card):
    """An onnxruntime session of the model's exported step (exported once per model hash), with
    its threads yielding rather than spinning (ROAD's imputation workers share the cores), or
    None where the model exports none."""
    from avo_xai.models.capabilities import exports_onnx
    from avo_xai.models.onnx_cache import cached_onnx

    if not exports_onnx(model) or getattr(card, "input_size", None) is None:
        return None
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if getattr(card, "sha256", None):  # the export cache is keyed by the weights' hash
        return ort.InferenceSession(str(cached_onnx(model, card)), sess_options=opts,
                                    providers=["CPUExecutionProvider"])
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory(prefix="avo-xai-onnx-") as tmp:  # weights without a hash: never cached
        path = model.export_onnx(Path(tmp) / "step.onnx", tuple(card.input_size))
        return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class OnnxPairFunction:
    """``(prev, cur) -> F``, (B, 3, H, W) images in [0, 1] each, of one frame with its recurrent
    state and reference held, through an onnxruntime session of the model's step (inputs pair, h,
    c; outputs the native step output and the new state). No gradients: a forward for curves."""

    pairs_per_call = 64  # onnxruntime's throughput still grows past 32 pairs a call

    def __init__(self, session, model, target, state, reference=None, t_star=None) -> None:
        held = state_tensors(state)
        if len(held) != 2:
            raise ValueError("the exported step takes an (h, c) state")
        self.session, self.model, self.target = session, model, target
        self.h, self.c = (s.detach().cpu().numpy().astype(np.float32) for s in held)
        self.reference, self.t_star = reference, t_star

    def __call__(self, prev: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        batch = len(prev)
        with torch.no_grad():
            pair = torch.cat([self.model.preprocess(prev.cpu()), self.model.preprocess(cur.cpu())], dim=1)
            feed = {"pair": np.ascontiguousarray(pair.numpy(), np.float32),
                    "h": np.repeat(self.h, batch, 0), "c": np.repeat(self.c, batch, 0)}
            native = torch.from_numpy(self.session.run(["xi"], feed)[0])
            xi = self.model.to_xi(native, _rows(self.reference, batch))
            return self.target(xi, _rows(self.t_star, batch))


def _rows(t: torch.Tensor | None, batch: int) -> torch.Tensor | None:
    """A batch-1 tensor on the CPU repeated to ``batch`` rows."""
    if t is None:
        return None
    t = t.cpu()
    return t if t.shape[0] == batch else t.expand(batch, *t.shape[1:]).contiguous()
