"""The faithfulness curves' pair forward on onnxruntime: the same F as the explained function
of the frame, for the shipped models and the held state and reference of a real context."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avo_xai.attribution.explained import ExplainedFunction
from avo_xai.attribution.targets import resolve_target
from avo_xai.inference.onnx_forward import OnnxPairFunction, onnx_pair_session


@pytest.mark.parametrize("spec", ["avo", "deepvo"])
@pytest.mark.parametrize("target", ["trans_norm", "ry"])
def test_onnx_pair_function_equals_the_explained_function(spec, target, tmp_path, monkeypatch):
    from avo_xai.models.registry import load_model

    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path))
    model, card = load_model(spec)
    h, w = card.input_size
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(6, 3, h, w, generator=g)

    class Stack:  # the context pass reads model pairs of consecutive frames
        def model_pairs(self, m, start, stop):
            x = m.preprocess(frames)
            return torch.cat([x[start - 1:stop - 1], x[start:stop]], 1)

    state = model.zero_state(1, torch.zeros(1))
    with torch.no_grad():  # a state that is not zero: a few real steps
        for k in range(1, 4):
            _, state = model.step(Stack().model_pairs(model, k, k + 1), state)
    fn = ExplainedFunction(model, resolve_target(target), state=state)
    session = onnx_pair_session(model, card)
    assert session is not None
    fast = OnnxPairFunction(session, model, fn.target, fn.state, fn.reference, fn.t_star)
    prev, cur = torch.rand(5, 3, h, w, generator=g), torch.rand(5, 3, h, w, generator=g)
    with torch.no_grad():
        expected = fn(prev, cur).numpy()
    got = fast(prev, cur).numpy()
    assert got.shape == (5,)
    assert np.allclose(got, expected, rtol=1e-4, atol=1e-5), (got, expected)
    # a different held state gives a different F: the state really is fed
    other = OnnxPairFunction(session, model, fn.target, tuple(torch.zeros_like(s) for s in state), None, None)
    assert not np.allclose(other(prev, cur).numpy(), got, rtol=1e-3, atol=1e-4)


def test_a_model_that_exports_nothing_has_no_session():
    class Plain(torch.nn.Module):
        pass

    assert onnx_pair_session(Plain(), None) is None


def test_weights_without_a_hash_are_exported_afresh_not_taken_from_the_cache(tmp_path, monkeypatch):
    """Two networks of the same architecture and size whose cards carry no hash must not share
    one cached export: each session computes its own network's F."""
    from avo_xai.models.protocol import ModelCard
    from avo_xai.models.registry import load_model

    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path))
    model, card = load_model("avo")
    h, w = card.input_size
    other, _ = load_model("avo")
    with torch.no_grad():
        for p in other.parameters():
            p.mul_(0.9)
    bare = ModelCard(kind="python", arch=card.arch, path=None, sha256=None, input_size=(h, w))
    state = model.zero_state(1, torch.zeros(1))
    target = resolve_target("trans_norm")
    prev, cur = torch.rand(2, 3, h, w), torch.rand(2, 3, h, w)
    for net in (model, other):
        f = OnnxPairFunction(onnx_pair_session(net, bare), net, target, state)
        with torch.no_grad():
            expected = ExplainedFunction(net, target, state=state)(prev, cur).numpy()
        assert np.allclose(f(prev, cur).numpy(), expected, rtol=1e-4, atol=1e-5)
    assert not (tmp_path / "onnx").exists() or not any((tmp_path / "onnx").iterdir())  # nothing cached
