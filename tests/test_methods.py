"""Attribution methods behind one interface (captum's, and AVO's own attention), motion
baselines, signed maps and the quadrature-error tolerance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avo_xai.attribution.baselines import FrameBaseline, baseline_images, parse_baseline
from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.attribution.methods import GradientShapMethod, METHODS, OcclusionMethod
from avo_xai.data.kitti import KittiOdometry
from avo_xai.errors import AvoXaiError
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.vonet.checkpoint import load_checkpoint
from avo_xai.models.protocol import ModelCard, as_vo_model
from avo_xai.viz.overlay import signed_overlay

BOX = (slice(16, 32), slice(32, 64))  # aligned with 16-pixel occlusion windows


class RegionModel(torch.nn.Module):
    """No state; xi depends on the pixels of one box of the current frame only (a linear term and
    a square term, so that gradients differ from gradient x input)."""

    input_size = (32, 96)
    context = "none"

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.linspace(0.5, 1.5, 6))
        self.conv = torch.nn.Conv2d(6, 4, 3, padding=1)  # a layer for Grad-CAM; its output is unused

    def step(self, pair, state):
        self.conv(pair)
        patch = pair[:, 3:, BOX[0], BOX[1]]
        m = (patch ** 2).mean(dim=(1, 2, 3)) + patch.mean(dim=(1, 2, 3))
        return m[:, None] * self.w, None


def _card(model) -> ModelCard:
    return ModelCard(kind="python", arch="region", path=None, sha256="1" * 64, input_size=model.input_size)


@pytest.fixture(scope="module")
def stack(kitti_mini):
    seq = KittiOdometry(kitti_mini).sequence("06")
    return FrameStack.load(seq, range(8), (32, 96), progress=False)


def _labels(frame, size):
    lab = np.zeros(size, np.int64)
    lab[BOX] = 7  # the box is one class, the rest another
    lab[:, :16] = 3
    return lab


@pytest.mark.parametrize("method", ["ig", "saliency", "input_x_gradient", "smoothgrad", "vargrad", "gradient_shap",
                                    "occlusion", "feature_ablation"])
def test_a_model_of_one_region_gets_attribution_there_only(stack, method):
    model = as_vo_model(RegionModel())
    # GradientShap's completeness holds in expectation: enough samples that one run shows it
    chosen = GradientShapMethod(samples=128) if method == "gradient_shap" else method
    engine = SequenceExplainer(model, _card(model), AttributionSettings(target="tz", baseline="black", steps=16),
                               method=chosen, labels=_labels if method == "feature_ablation" else None)
    result = engine.explain(stack, range(3, 5), progress=False)
    assert result.method == method
    for fa in result.frames:
        # the previous frame does not enter (a segment ablates one class in both frames at once, so
        # there the box's class shares its effect with the box of the previous frame)
        maps = [fa.cur, fa.prev] if method == "feature_ablation" else [fa.cur]
        if method != "feature_ablation":
            assert np.abs(fa.prev).max() == 0.0
        for a in maps:
            outside = np.abs(a).sum(0).copy()
            inside = outside[BOX].sum()
            outside[BOX] = 0.0
            assert inside > 0 and outside.max() <= 1e-7 * inside
    if method in ("ig", "gradient_shap"):
        assert result.frames[0].completeness < (1e-3 if method == "ig" else 0.3)
    else:
        assert np.isnan(result.frames[0].completeness)


def test_feature_ablation_mass_is_the_ablation_effect_of_the_class(stack):
    model = as_vo_model(RegionModel())
    engine = SequenceExplainer(model, _card(model), AttributionSettings(target="tz", baseline="black"),
                               method="feature_ablation", labels=_labels)
    fa = engine.explain(stack, range(3, 4), progress=False).frames[0]
    mass = fa.prev.sum() + fa.cur.sum()
    # the box's class replaced by black in both images: F drops to F(black), the whole difference
    assert mass == pytest.approx(fa.f_input - fa.f_baseline, rel=1e-4)


@pytest.mark.parametrize("arch", ["avo", "deepvo"])
def test_every_method_runs_on_the_project_models(tiny_checkpoints, stack, arch):
    ckpt = load_checkpoint(tiny_checkpoints[arch])
    model = ckpt.build_model()
    st = FrameStack.load(stack.sequence, range(4), tuple(ckpt.input_size), progress=False)
    ctx = run_context(model, st)
    for name in METHODS:
        if name == "attention" and arch == "deepvo":
            with pytest.raises(AvoXaiError, match="self-attention"):
                SequenceExplainer(model, ckpt, AttributionSettings(steps=4), method=name).explain(st, range(2, 3), context=ctx,
                                                                                         progress=False)
            continue
        method = OcclusionMethod(window=8, stride=8) if name == "occlusion" else name
        engine = SequenceExplainer(model, ckpt, AttributionSettings(steps=4), method=method,
                                   labels=_labels if name == "feature_ablation" else None)
        fa = engine.explain(st, range(2, 3), context=ctx, progress=False).frames[0]
        assert fa.prev.shape == fa.cur.shape == (3, *ckpt.input_size)
        assert np.isfinite(fa.prev).all() and np.abs(fa.saliency()).sum() > 0, name
        if name == "attention":
            assert engine._extras["gamma"] == pytest.approx(float(model.attention.gamma))
            assert fa.prev.min() >= 0


def test_ig_through_the_generic_method_equals_the_fast_engine(tiny_checkpoints, stack):
    from avo_xai.attribution.methods import FrameProblem, IntegratedGradientsMethod

    ckpt = load_checkpoint(tiny_checkpoints["deepvo"])
    model = ckpt.build_model()
    st = FrameStack.load(stack.sequence, range(6), tuple(ckpt.input_size), progress=False)
    fast = SequenceExplainer(model, ckpt, AttributionSettings(steps=16)).explain(st, range(4, 5), progress=False).frames[0]
    generic = SequenceExplainer(model, ckpt, AttributionSettings(steps=16), method="saliency")
    ctx = run_context(model, st)
    prev, cur = st.images(3, 5)[0:1], st.images(3, 5)[1:2]
    state = ctx.state_before(4)
    p = FrameProblem(forward=generic.function(state), prev=prev, cur=cur, base_prev=torch.zeros_like(prev),
                     base_cur=torch.zeros_like(cur), args=(), frame=4, seed=0, model=model, steps=16)
    a_prev, a_cur = IntegratedGradientsMethod()(p)
    both = np.concatenate([fast.prev, fast.cur])
    other = torch.cat([a_prev, a_cur], 1)[0].detach().numpy()
    assert np.linalg.norm(both - other) / np.linalg.norm(both) < 2e-3


def test_the_cache_tells_methods_apart(tiny_checkpoints, stack, tmp_path):
    ckpt = load_checkpoint(tiny_checkpoints["deepvo"])
    model = ckpt.build_model()
    st = FrameStack.load(stack.sequence, range(4), tuple(ckpt.input_size), progress=False)
    cache = AttributionCache(tmp_path)
    ig = SequenceExplainer(model, ckpt, AttributionSettings(steps=8)).explain(st, range(2, 4), cache=cache, progress=False)
    sal = SequenceExplainer(model, ckpt, AttributionSettings(steps=8), method="saliency").explain(st, range(2, 4), cache=cache,
                                                                                         progress=False)
    assert cache.hits == 0
    assert not np.allclose(ig.frames[0].cur, sal.frames[0].cur)
    again = SequenceExplainer(model, ckpt, AttributionSettings(steps=8), method="saliency").explain(st, range(2, 4), cache=cache,
                                                                                           progress=False)
    assert cache.hits == 2 and np.allclose(again.frames[0].cur, sal.frames[0].cur, atol=1e-3 * np.abs(sal.frames[0].cur).max())


# -- motion baselines --------------------------------------------------------------------------------
def test_parse_baseline_names_and_offsets():
    assert parse_baseline("black") == "black"
    assert parse_baseline("static") == FrameBaseline(-1) and FrameBaseline(-1).name == "static"
    assert parse_baseline("frame-3") == FrameBaseline(-3) and FrameBaseline(-3).name == "frame-3"
    assert parse_baseline("frame-0").name == "frame-0"
    for bad in ("frame+2", "grey", "frame-x"):
        with pytest.raises(AvoXaiError):
            parse_baseline(bad)


@pytest.mark.parametrize("arch", ["avo", "deepvo"])
def test_static_baseline_explains_the_motion_of_the_pair(tiny_checkpoints, kitti_mini, arch):
    ckpt = load_checkpoint(tiny_checkpoints[arch])
    model = ckpt.build_model()
    st = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(6), tuple(ckpt.input_size), progress=False)
    ctx = run_context(model, st)
    engine = SequenceExplainer(model, ckpt, AttributionSettings(baseline="static", target="tz", steps=32))
    result = engine.explain(st, range(3, 5), context=ctx, progress=False)
    assert result.baseline == "static"
    for fa in result.frames:
        assert np.abs(fa.prev).max() == 0.0  # the baseline's first image is frame t-1 itself
        # an untrained tiny model barely reacts to motion, so the relative error is ill-conditioned:
        # the absolute one is checked against the output's scale
        assert abs(fa.delta) < 1e-3 * abs(fa.f_input)
        # F(baseline) is the model on the pair (t-1, t-1) from the same state
        pair = st.model_pairs(model, fa.frame, fa.frame + 1)
        still = torch.cat([pair[:, :3], pair[:, :3]], 1)
        h, c = ctx.state_before(fa.frame)
        with torch.no_grad():
            xi, _ = model.step(still, (h, c))
        assert fa.f_baseline == pytest.approx(float(xi[0, 2]), rel=1e-4, abs=1e-6)
    bp, bc = baseline_images("frame-2", st, 4)
    assert torch.equal(bp, st.images(2, 3)) and torch.equal(bc, st.images(2, 3))
    with pytest.raises(AvoXaiError, match="before the sequence start"):
        SequenceExplainer(model, ckpt, AttributionSettings(baseline="frame-5", steps=4)).explain(st, range(2, 3), progress=False)


def test_tolerance_bounds_the_quadrature_error(tiny_checkpoints, kitti_mini):
    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    model = ckpt.build_model()
    st = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(4), tuple(ckpt.input_size), progress=False)
    result = SequenceExplainer(model, ckpt, AttributionSettings(steps=2, tolerance=5e-3, max_steps=256, rule="nested")).explain(
        st, range(2, 4), progress=False)
    for fa in result.frames:
        assert fa.steps > 4 and np.isfinite(fa.quadrature_error)
        assert fa.quadrature_error <= 5e-3 or fa.steps == 108  # the last level within --max-steps
    plain = SequenceExplainer(model, ckpt, AttributionSettings(steps=8)).explain(st, range(2, 3), progress=False)
    assert np.isnan(plain.frames[0].quadrature_error)


def test_signed_maps_and_overlay():
    rgb = np.full((4, 6, 3), 128, np.uint8)
    m = np.zeros((4, 6), np.float32)
    m[:, :3], m[:, 3:] = 1.0, -1.0
    out = signed_overlay(rgb, m, clip=1.0)
    assert out[0, 0, 0] > out[0, 0, 2] and out[0, 5, 2] > out[0, 5, 0]
    from avo_xai.attribution.result import FrameAttribution

    fa = FrameAttribution(frame=1, prev=-np.ones((3, 2, 2), np.float32), cur=np.full((3, 2, 2), 2, np.float32),
                          f_input=1.0, f_baseline=0.5, delta=0.0, steps=4)
    assert np.allclose(fa.saliency("signed"), 3.0) and np.allclose(fa.saliency(), 9.0)
    assert fa.covered_share == pytest.approx(0.5)
