"""The memory and lag attributions on the frozen step (issue 37): BatchNorm folded, channels_last,
the pair integrated after the first convolution, no weight gradients, and the same values as the
raw network's generic route to 1e-5."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avo_xai.attribution.engine import AttributionSettings
from avo_xai.attribution.memory import FrozenJointPath, MemoryAttribution
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.vonet.checkpoint import load_checkpoint
from avo_xai.trust.base import TrustContext, TrustSettings
from avo_xai.trust.lags import STATE_LAG, attribute_lags

SCALARS = ("f_input", "f_baseline", "f_memoryless", "f_pairless", "pair_sum", "memory_sum")


def _setup(tiny_checkpoints, kitti_mini, arch):
    ckpt = load_checkpoint(tiny_checkpoints[arch])
    net = ckpt.build_model()
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(0, 8), tuple(net.input_size),
                            progress=False)
    return ckpt, net, stack, run_context(net, stack)


def _close(a, b, scale):
    """Within 1e-5 of ``scale``, the size of F (float32 resolves F, and what sums to its changes,
    to about 1e-7 of it)."""
    return abs(a - b) <= 1e-5 * scale


@pytest.mark.filterwarnings("ignore:.*memory attribution completeness")  # untrained tiny models, few steps
@pytest.mark.parametrize("arch", ["avo", "deepvo"])
@pytest.mark.parametrize("state_baseline", ["zero", "start"])
def test_memory_attribution_on_the_frozen_step_equals_the_raw_networks(tiny_checkpoints, kitti_mini, arch,
                                                                         state_baseline):
    ckpt, net, stack, ctx = _setup(tiny_checkpoints, kitti_mini, arch)
    seen = []
    original = FrozenJointPath.attribute

    def spy(self, *args, **kwargs):
        seen.append(type(self.step).__name__)
        return original(self, *args, **kwargs)

    runs = {}
    for frozen in (False, True):
        mem = MemoryAttribution(net, ckpt, target="trans_norm", steps=8, state_baseline=state_baseline,
                                baseline="mean", frozen=frozen)
        FrozenJointPath.attribute = spy
        try:
            runs[frozen] = mem.explain(stack, range(4, 6), context=ctx, progress=False)
        finally:
            FrozenJointPath.attribute = original
    assert seen == ["FrozenStep"] * 2  # the frozen run integrated on the frozen step, every frame
    for raw, fast in zip(runs[False].frames, runs[True].frames):
        scale = max(abs(raw.f_input), abs(raw.f_baseline))
        assert abs(raw.gap) > 1e-4
        for name in SCALARS:
            assert _close(getattr(raw, name), getattr(fast, name), scale), (name, getattr(raw, name), getattr(fast, name))
        assert len(fast.memory_parts) == len(raw.memory_parts) == 2
        assert all(_close(a, b, scale) for a, b in zip(raw.memory_parts, fast.memory_parts))
        for m_raw, m_fast in ((raw.prev_map, fast.prev_map), (raw.cur_map, fast.cur_map)):
            assert m_fast.shape == m_raw.shape and m_fast.dtype == m_raw.dtype
            assert np.abs(m_fast - m_raw).max() <= 1e-5 * np.abs(m_raw).max()
        assert fast.completeness == pytest.approx(raw.completeness, abs=1e-4)


@pytest.mark.parametrize("arch", ["avo", "deepvo"])
def test_lag_attributions_on_the_frozen_step_equal_the_raw_networks(tiny_checkpoints, kitti_mini, arch):
    ckpt, net, stack, ctx = _setup(tiny_checkpoints, kitti_mini, arch)
    tc = TrustContext(name=arch, model=net, card=ckpt, stack=stack, frames=range(7, 8),
                      settings=AttributionSettings(target="trans_norm", baseline="black", steps=6),
                      trust=TrustSettings(lags=3), context=ctx)
    for t in tc.frames:
        raw = attribute_lags(tc, t, 3, 6, frozen=False)
        fast = attribute_lags(tc, t, 3, 6)  # the default: the frozen step
        sums_raw, f_x, f_b, maps_raw = raw
        sums_fast, f_x2, f_b2, maps_fast = fast
        scale = max(abs(f_x), abs(f_b))
        assert abs(f_x - f_b) > 1e-4 and sorted(sums_fast) == sorted(sums_raw) == [STATE_LAG, *range(4)]
        assert _close(f_x, f_x2, scale) and _close(f_b, f_b2, scale)
        assert all(_close(sums_raw[k], sums_fast[k], scale) for k in sums_raw), (sums_raw, sums_fast)
        assert maps_fast.shape == maps_raw.shape
        assert np.abs(maps_fast - maps_raw).max() <= 1e-5 * np.abs(maps_raw).max()


def test_a_model_without_a_frozen_step_keeps_the_generic_route(kitti_mini):
    """A protocol model that is not a VONet (no frozen_step) is integrated as before."""
    from avo_xai.models.protocol import ModelCard, as_vo_model

    class Recurrent(torch.nn.Module):
        input_size = (24, 72)
        context = "sequence"

        def __init__(self):
            super().__init__()
            torch.manual_seed(0)
            self.conv = torch.nn.Conv2d(6, 3, 5, stride=4)

        def initial_state(self, batch, like):
            return torch.zeros(batch, 3, device=like.device)

        def step(self, pair, state):
            h = torch.tanh(self.conv(pair).mean(dim=(2, 3)) + 0.5 * state)
            return torch.cat([h, h], 1), h

    model = as_vo_model(Recurrent(), "recurrent")
    card = ModelCard(kind="test", arch="recurrent", path=None, sha256="3" * 64, input_size=(24, 72))
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(0, 6), (24, 72), progress=False)
    assert not FrozenJointPath.available(model, None)
    res = MemoryAttribution(model, card, target="tx", steps=32).explain(stack, range(3, 5), progress=False)
    assert all(f.completeness < 0.01 and abs(f.memory_sum) > 0 for f in res.frames)
