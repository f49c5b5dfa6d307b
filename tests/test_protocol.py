"""The model protocol: any VO network through the generic path, with the frozen path's results."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.inference.predict import predict_sequence
from avo_xai.models.vonet.checkpoint import load_checkpoint
from avo_xai.models.protocol import ContextSpec, ModelCard, ModuleAdapter, VOModel, as_vo_model


class Hidden(torch.nn.Module):
    """A VONet seen only through the protocol's required members (no fast path)."""

    def __init__(self, net) -> None:
        super().__init__()
        self.net = net
        self.input_size = net.input_size

    def step(self, pair, state):
        return self.net.step(pair, state)

    def initial_state(self, batch, like):
        return self.net.zero_state(batch, like)


class RegionModel(torch.nn.Module):
    """No state; xi depends on the pixels of one box of the current frame only."""

    input_size = (32, 104)
    context = "none"
    box = (slice(8, 20), slice(40, 70))

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.linspace(0.5, 1.5, 6))

    def step(self, pair, state):
        patch = pair[:, 3:, self.box[0], self.box[1]]
        m = (patch ** 2).mean(dim=(1, 2, 3))
        return m[:, None] * self.w, None


def _card(model, sha="0" * 64) -> ModelCard:
    return ModelCard(kind="python", arch="test", path=None, sha256=sha, input_size=model.input_size)


@pytest.fixture(scope="module")
def seq06(kitti_mini):
    return KittiOdometry(kitti_mini).sequence("06")


def test_vonet_implements_the_protocol(tiny_checkpoints):
    net = load_checkpoint(tiny_checkpoints["avo"]).build_model()
    assert isinstance(net, VOModel) and as_vo_model(net) is net
    assert net.context.kind == "sequence" and net.input_size == (32, 104)
    adapted = as_vo_model(Hidden(net))
    assert isinstance(adapted, ModuleAdapter) and adapted.context.kind == "sequence"


def test_generic_path_equals_the_frozen_path(tiny_checkpoints, seq06):
    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    net = ckpt.build_model()
    stack = FrameStack.load(seq06, range(8), ckpt.input_size, progress=False)
    settings = AttributionSettings(target="tz", baseline="blur", steps=16)
    fast = SequenceExplainer(net, ckpt, settings).explain(stack, range(5, 8), progress=False)
    generic_engine = SequenceExplainer(as_vo_model(Hidden(net)), ckpt, settings)
    assert not generic_engine.fast
    generic = generic_engine.explain(stack, range(5, 8), progress=False)
    for a, b in zip(fast.frames, generic.frames):
        assert a.f_input == pytest.approx(b.f_input, rel=1e-5, abs=1e-7)
        assert a.f_baseline == pytest.approx(b.f_baseline, rel=1e-5, abs=1e-7)
        for x, y in ((a.prev, b.prev), (a.cur, b.cur)):
            assert np.linalg.norm(x - y) / np.linalg.norm(x) < 1e-3
        assert b.completeness == pytest.approx(a.completeness, abs=1e-3)


def test_generic_context_and_trajectory_equal_vonet(tiny_checkpoints, seq06):
    ckpt = load_checkpoint(tiny_checkpoints["deepvo"])
    net = ckpt.build_model()
    stack = FrameStack.load(seq06, range(10), ckpt.input_size, progress=False)
    fast, generic = run_context(net, stack), run_context(as_vo_model(Hidden(net)), stack)
    assert torch.allclose(fast.xi, generic.xi, atol=1e-6) and torch.allclose(fast.h, generic.h, atol=1e-6)
    a = predict_sequence(net, stack, progress=False)
    b = predict_sequence(as_vo_model(Hidden(net)), stack, progress=False)
    assert np.abs(a.poses - b.poses).max() < 1e-5


def test_a_model_of_one_region_gets_all_attribution_there(seq06):
    model = as_vo_model(RegionModel())
    assert model.context.kind == "none"
    stack = FrameStack.load(seq06, range(6), model.input_size, progress=False)
    res = SequenceExplainer(model, _card(model), AttributionSettings(target="trans_norm", baseline="black", steps=32)).explain(
        stack, range(2, 5), progress=False)
    ys, xs = RegionModel.box
    for fa in res.frames:
        assert np.abs(fa.prev).sum() == 0  # the previous frame plays no part
        inside = np.abs(fa.cur[:, ys, xs]).sum()
        assert inside > 0 and np.abs(fa.cur).sum() == pytest.approx(inside, rel=1e-6)
        assert fa.completeness < 1e-3


def test_window_context_restarts_the_state_every_window(tiny_checkpoints, seq06):
    ckpt = load_checkpoint(tiny_checkpoints["deepvo"])
    net = ckpt.build_model()

    class Windowed(Hidden):
        context = ContextSpec("window", 4)

    model = as_vo_model(Windowed(net))
    stack = FrameStack.load(seq06, range(12), ckpt.input_size, progress=False)
    ctx = run_context(model, stack, batch=3)
    for t in (1, 2, 3, 7, 11):  # frame t's window starts at max(0, t - 3), from a zero state
        state, previous = None, None
        for k in range(max(1, t - 2), t + 1):
            before, reference = state, previous
            xi, state = net.step(stack.model_pairs(net, k, k + 1), state)
            previous = xi
        assert torch.allclose(ctx.xi_at(t), xi[0], atol=1e-6)
        if before is None:
            assert torch.count_nonzero(ctx.state_before(t)[0]) == 0 and ctx.reference_before(t) is None
        else:
            assert torch.allclose(ctx.state_before(t)[0], before[0], atol=1e-6)
            assert torch.allclose(ctx.reference_before(t), reference, atol=1e-6)
    # attribution explains the window's step: F(x) is the window's xi of the frame
    res = SequenceExplainer(model, ckpt, AttributionSettings(target="tz", steps=8)).explain(stack, range(9, 11), progress=False)
    for f in res.frames:
        assert f.f_input == pytest.approx(float(ctx.xi_at(f.frame)[2]), rel=1e-5) and np.isfinite(f.cur).all()


def test_callable_target_and_baseline(tiny_checkpoints, seq06, tmp_path):
    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    net = ckpt.build_model()
    stack = FrameStack.load(seq06, range(6), ckpt.input_size, progress=False)

    def forward_speed(xi, T_star=None):
        return xi[:, 2]

    gray = torch.zeros(1, 3, *ckpt.input_size)  # mid-gray in the network's input space
    named = SequenceExplainer(net, ckpt, AttributionSettings(target="tz", baseline="mean", steps=8)).explain(
        stack, range(3, 5), progress=False)
    custom = SequenceExplainer(net, ckpt, AttributionSettings(target=forward_speed, baseline=gray, steps=8)).explain(
        stack, range(3, 5), progress=False)
    assert custom.target == "custom" and custom.baseline == "custom"
    cache = AttributionCache(tmp_path / "cache")  # unnamed callables are never cached
    SequenceExplainer(net, ckpt, AttributionSettings(target=forward_speed, baseline=gray, steps=8)).explain(
        stack, range(3, 5), cache=cache, progress=False)
    assert cache.hits == 0 and not any((tmp_path / "cache").rglob("*.npz"))
    for a, b in zip(named.frames, custom.frames):
        assert a.f_input == pytest.approx(b.f_input)  # the same target value
        assert b.f_baseline != pytest.approx(a.f_baseline)  # another baseline
        assert np.isfinite(b.cur).all()
