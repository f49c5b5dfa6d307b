"""Faithfulness metrics for regression targets: deletion / insertion curves (plain and ROAD),
their areas, captum's infidelity and sensitivity, and a cross-check against Quantus."""

from __future__ import annotations

import warnings

import matplotlib
import numpy as np
import pytest
import torch
from scipy import ndimage

from avo_xai.errors import AvoXaiError
from avo_xai.attribution.explained import ExplainedFunction
from avo_xai.trust.curves import PatchGrid, auc_frame, evaluate_pairs, faithfulness_of_frame
from avo_xai.trust.perturbation import infidelity, sensitivity
from avo_xai.trust.road import noisy_linear_imputation

matplotlib.use("Agg")

H = W = 32
REGION = (slice(8, 24), slice(8, 24))  # four 8-px patches of the current frame


def _region_model(seed: int = 0):
    """F(prev, cur) = a positive weighted sum over a 16 x 16 block of cur: nothing else matters."""
    w = torch.zeros(3, H, W)
    w[:, REGION[0], REGION[1]] = torch.rand(3, 16, 16, generator=torch.Generator().manual_seed(seed)) + 0.5
    return w, (lambda prev, cur: (cur * w).flatten(1).sum(1))


def _pair_images(seed: int = 1, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.2, 1.0, (2, 3, h, w)).astype(np.float32)


def _region_curves(**kw):
    w, forward = _region_model()
    x = _pair_images()
    b = np.zeros_like(x)
    attr_cur = w.numpy() * (x[1] - b[1])  # exact: gradient x (x - b) of a linear model is its IG
    attr_prev = np.zeros_like(attr_cur)
    kw = {"steps": 31, "replacements": ("plain",), **kw}
    return faithfulness_of_frame(forward, x[0], x[1], b[0], b[1], attr_prev, attr_cur, frame=5, **kw), attr_cur


# -- (a) a model that depends on one region only -----------------------------------------------

def test_region_model_gets_all_attribution_and_flat_curves_elsewhere():
    curves, attr_cur = _region_curves()
    grid = PatchGrid(H, W, 8)
    labels = grid.labels()
    region_patches = set(np.unique(labels[1][REGION]))
    relevance = grid.relevance(np.stack([np.zeros_like(attr_cur), attr_cur]))
    assert set(np.flatnonzero(relevance)) == region_patches  # all attribution in the region's patches
    n, k = grid.n, len(region_patches)
    assert (curves.n_patches, k) == (n, 4) and list(curves.counts) == list(range(n + 1))

    fx, fb = curves.f_input, curves.f_baseline
    morf = curves.curve("deletion", "morf")
    assert np.all(morf[:k] > fb + 1e-3) and np.allclose(morf[k:], fb, atol=1e-5)  # gone with the region
    lerf = curves.curve("deletion", "lerf")
    assert np.allclose(lerf[:n - k + 1], fx, rtol=1e-6)  # flat while other patches go
    assert np.all(lerf[n - k + 1:-1] < fx - 1e-3) and np.isclose(lerf[-1], fb, atol=1e-5)
    ins = curves.curve("insertion", "morf")
    assert np.allclose(ins[k:], fx, rtol=1e-6) and np.all(ins[:k] < fx - 1e-3)

    a = {o: curves.auc("deletion", o) for o in ("morf", "random", "lerf")}
    assert a["morf"] < a["random"] < a["lerf"]
    i = {o: curves.auc("insertion", o) for o in ("morf", "random", "lerf")}
    assert i["morf"] > i["random"] > i["lerf"]


def test_abs_ranking_finds_a_negative_region_that_signed_ranking_puts_last():
    signed, _ = _region_curves(orders=("morf",), kinds=("deletion",), steps=3)
    w, forward = _region_model()
    x = _pair_images()
    b = np.zeros_like(x)
    negated = -(w.numpy() * x[1])
    kw = {"orders": ("morf",), "kinds": ("deletion",), "replacements": ("plain",), "steps": 31}
    by_sign = faithfulness_of_frame(forward, x[0], x[1], b[0], b[1], np.zeros_like(negated), negated, **kw)
    by_abs = faithfulness_of_frame(forward, x[0], x[1], b[0], b[1], np.zeros_like(negated), negated, by="abs", **kw)
    assert by_abs.auc("deletion", "morf") < 0.2 < 0.8 < by_sign.auc("deletion", "morf")
    assert by_abs.by == "abs" and signed.by == "signed"


def test_random_order_is_seeded_and_auc_table_spans_models_and_methods():
    one, _ = _region_curves(orders=("random",), n_random=3, seed=4)
    again, _ = _region_curves(orders=("random",), n_random=3, seed=4)
    other, _ = _region_curves(orders=("random",), n_random=3, seed=5)
    key = ("deletion", "random", "plain")
    assert np.array_equal(one.curves[key], again.curves[key])
    assert not np.array_equal(one.curves[key], other.curves[key])
    assert np.all(one.random_std[key] >= 0) and one.random_std[key].max() > 0

    table = auc_frame({("avo", "ig"): [one, other], ("deepvo", "grad"): [again]})
    assert list(table.columns) == ["model", "method", "frame", "kind", "order", "replacement", "auc"]
    assert len(table) == 3 * 2 and set(table["model"]) == {"avo", "deepvo"}
    assert table.loc[table["model"] == "deepvo", "auc"].tolist() == [again.auc("deletion", "random"),
                                                                       again.auc("insertion", "random")]
    long = one.curve_table(model="avo")
    assert len(long) == 2 * len(one.fractions)
    assert np.allclose(long.loc[long["kind"] == "deletion", "f"], one.curves[key])


# -- (b) end points on a real tiny model -----------------------------------------------------

@pytest.mark.parametrize("arch", ["avo", "deepvo"])
def test_plain_curves_end_at_f_input_and_f_baseline(arch, tiny_checkpoints, kitti_mini):
    from avo_xai.attribution.targets import TranslationNorm
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.models.vonet.checkpoint import load_checkpoint

    model = load_checkpoint(tiny_checkpoints[arch]).build_model()
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(0, 2), (32, 104), progress=False)
    img = stack.images(0, 2)
    prev, cur = img[0:1], img[1:2]
    blur = [torch.from_numpy(ndimage.gaussian_filter(t.numpy(), (0, 0, 4, 4))) for t in (prev, cur)]
    state = model.zero_state(1, prev)
    forward = ExplainedFunction(model, TranslationNorm(), state)

    def direct(p, c):  # the target computed without the module under test
        with torch.no_grad():
            xi, _ = model.step(torch.cat([p - 0.5, c - 0.5], 1), model.zero_state(1, p))
        return float(torch.sqrt((xi[:, :3] ** 2).sum()))

    p_, c_ = prev.clone().requires_grad_(), cur.clone().requires_grad_()
    g_prev, g_cur = torch.autograd.grad(forward(p_, c_).sum(), (p_, c_))
    attr = [(g * (x - bb))[0] for g, x, bb in ((g_prev, prev, blur[0]), (g_cur, cur, blur[1]))]
    curves = faithfulness_of_frame(forward, prev[0], cur[0], blur[0][0], blur[1][0], *attr, frame=1, steps=4,
                                   orders=("morf", "random"), n_random=2)
    fx, fb = direct(prev, cur), direct(*blur)
    assert abs(fx - fb) > 1e-4  # the check below could tell the two apart
    assert np.isclose(curves.f_input, fx, rtol=1e-5) and np.isclose(curves.f_baseline, fb, rtol=1e-5)
    for order in ("morf", "random"):
        deletion, insertion = curves.curve("deletion", order), curves.curve("insertion", order)
        assert np.isclose(deletion[0], fx, rtol=1e-5) and np.isclose(deletion[-1], fb, rtol=1e-5)
        assert np.isclose(insertion[0], fb, rtol=1e-5) and np.isclose(insertion[-1], fx, rtol=1e-5)
        road_del, road_ins = curves.curve("deletion", order, "road"), curves.curve("insertion", order, "road")
        assert np.isnan(road_del[-1]) and np.all(np.isfinite(road_del[:-1])) and np.isclose(road_del[0], fx, rtol=1e-5)
        assert np.isnan(road_ins[0]) and np.all(np.isfinite(road_ins[1:])) and np.isclose(road_ins[-1], fx, rtol=1e-5)
    assert np.isfinite(curves.auc("deletion", "morf", "road"))
    assert curves.fractions[0] == 0 and curves.fractions[-1] == 1


# -- (c) ROAD's noisy linear imputation ----------------------------------------------------------

def _ramp(h: int = 24, w: int = 30) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([0.1 + 0.02 * xx + 0.01 * yy, 0.8 - 0.01 * xx + 0.005 * yy, 0.3 + 0.004 * xx - 0.008 * yy])


def _interior_mask(h: int = 24, w: int = 30) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[3:10, 4:12] = True  # a block
    m[14:21, 18:27] = True  # another
    m[12:20, 6:8] = True  # a thin L touching nothing else
    m[19, 6:14] = True
    return m


def test_road_imputation_is_exact_on_a_linear_image_without_noise():
    image, removed = _ramp().astype(np.float32), _interior_mask()
    damaged = image.copy()
    damaged[:, removed] = 0.0  # the removed values must not leak into the result
    out = noisy_linear_imputation(damaged, removed, sigma=0.0)
    assert np.allclose(out[:, removed], image[:, removed], atol=1e-5)
    assert np.array_equal(out[:, ~removed], image[:, ~removed])
    # at the image border the mean of the existing neighbours is exact on a constant image only
    edge = np.zeros_like(removed)
    edge[:5, :7] = True
    assert np.allclose(noisy_linear_imputation(np.full_like(image, 0.4), edge, 0.0)[:, edge], 0.4, atol=1e-6)
    assert not np.allclose(noisy_linear_imputation(damaged, edge, 0.0)[:, edge], image[:, edge], atol=1e-3)


def test_road_imputation_noise_is_seeded_and_only_on_removed_pixels():
    image, removed = _ramp().astype(np.float32), _interior_mask()
    a = noisy_linear_imputation(image, removed, 0.05, np.random.default_rng(7))
    b = noisy_linear_imputation(image, removed, 0.05, np.random.default_rng(7))
    c = noisy_linear_imputation(image, removed, 0.05, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.array_equal(a[:, ~removed], image[:, ~removed])
    residual = a[:, removed] - image[:, removed]
    assert 0.03 < residual.std() < 0.07


def test_road_imputation_without_known_pixels_needs_a_fallback():
    image = _ramp().astype(np.float32)
    everything = np.ones(image.shape[1:], bool)
    with pytest.raises(AvoXaiError, match="nothing to impute"):
        noisy_linear_imputation(image, everything, 0.0)
    fallback = np.full_like(image, 0.25)
    assert np.array_equal(noisy_linear_imputation(image, everything, 0.0, fallback=fallback), fallback)
    with pytest.raises(AvoXaiError, match="mask"):
        noisy_linear_imputation(image, everything[:-1], 0.0)


# -- (d) captum's infidelity and sensitivity --------------------------------------------------

def _linear_pair(seed: int = 2, h: int = 16, w: int = 16):
    g = torch.Generator().manual_seed(seed)
    wp, wc = torch.randn(3, h, w, generator=g), torch.randn(3, h, w, generator=g)
    return wp, wc, (lambda p, c: (p * wp).flatten(1).sum(1) + (c * wc).flatten(1).sum(1))


def test_infidelity_of_the_exact_attribution_of_a_linear_model_is_zero():
    wp, wc, forward = _linear_pair()
    x = torch.from_numpy(_pair_images(3, 16, 16))
    prev, cur = x[0:1].repeat(2, 1, 1, 1), x[1:2].repeat(2, 1, 1, 1)
    prev[1], cur[1] = torch.flip(prev[1], (-1,)), torch.flip(cur[1], (-1,))
    bp, bc = torch.full_like(prev, 0.1), torch.zeros_like(cur)
    exact = (wp * (prev - bp), wc * (cur - bc))
    perm = torch.randperm(exact[1][0].numel(), generator=torch.Generator().manual_seed(0))
    shuffled = (exact[0], exact[1].flatten(1)[:, perm].view_as(cur))
    good = infidelity(forward, (prev, cur), exact, baselines=(bp, bc), n_perturb=16, seed=1)
    bad = infidelity(forward, (prev, cur), shuffled, baselines=(bp, bc), n_perturb=16, seed=1)
    assert good.shape == (2,) and bad.shape == (2,)
    assert torch.all(good < 1e-6) and torch.all(bad > 1e-2) and torch.all(good < 1e-4 * bad)
    gradient_like = infidelity(forward, (prev[0], cur[0]), (wp, wc), n_perturb=8, seed=1)  # per unit input
    assert gradient_like.shape == (1,) and float(gradient_like) < 1e-6
    again = infidelity(forward, (prev, cur), shuffled, baselines=(bp, bc), n_perturb=16, seed=1)
    assert torch.equal(bad, again)


def test_sensitivity_of_a_gradient_explanation():
    _, _, linear = _linear_pair()
    x = torch.from_numpy(_pair_images(4, 16, 16))

    def gradient(forward):
        def explain(p, c):
            p, c = p.detach().requires_grad_(), c.detach().requires_grad_()
            return torch.autograd.grad(forward(p, c).sum(), (p, c))
        return explain

    flat = sensitivity(gradient(linear), (x[0], x[1]), radius=0.05, n_perturb=6, seed=0)
    assert flat.shape == (1,) and float(flat) < 1e-6

    def quadratic(p, c):
        return (linear(p, c) ** 2) / 100 + (c ** 2).flatten(1).sum(1)

    curved = sensitivity(gradient(quadratic), (x[0], x[1]), radius=0.05, n_perturb=6, seed=0)
    assert float(curved) > 1e-3
    assert torch.equal(curved, sensitivity(gradient(quadratic), (x[0], x[1]), radius=0.05, n_perturb=6, seed=0))


# -- (e) Quantus cross-check ----------------------------------------------------------------

def test_deletion_curve_matches_quantus_region_perturbation():
    """quantus.RegionPerturbation on a regression wrapped as a 1-wide output (y = 0): the pair is
    laid side by side, (3, H, 2W), so that its 8-px patches are exactly ours (W is a multiple of
    8); its curve is F(x) - F(x after k patches) for k = 1..n, ours is F itself."""
    import quantus

    h, w = 16, 24
    g = torch.Generator().manual_seed(0)
    wp, wc = torch.rand(3, h, w, generator=g) - 0.3, torch.rand(3, h, w, generator=g) - 0.3

    def forward(p, c):  # nonlinear, depends on both frames
        return torch.tanh((p * wp).flatten(1).sum(1) / 20) + (c * wc).flatten(1).sum(1) ** 2 / 1000

    class SideBySide(torch.nn.Module):
        def forward(self, x):
            return forward(x[..., :w], x[..., w:])[:, None]

    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (2, 3, h, w)).astype(np.float32)
    attr = rng.normal(size=(2, 3, h, w)).astype(np.float32)  # distinct patch sums: no ties in the order
    b = np.zeros_like(x)
    n = 2 * (h // 8) * (w // 8)
    for order in ("morf", "lerf"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            metric = quantus.RegionPerturbation(patch_size=8, order=order, regions_evaluation=n, abs=False,
                                                normalise=False, perturb_baseline=0.0, disable_warnings=True)
            theirs = np.asarray(metric(model=SideBySide().eval(), x_batch=np.concatenate(list(x), -1)[None],
                                       y_batch=np.zeros(1, int), a_batch=np.concatenate(list(attr), -1)[None],
                                       channel_first=True, softmax=False, device="cpu"))[0]
        ours = faithfulness_of_frame(forward, x[0], x[1], b[0], b[1], attr[0], attr[1], steps=n - 1,
                                     kinds=("deletion",), orders=(order,), replacements=("plain",))
        assert list(ours.counts) == list(range(n + 1))
        mine = ours.f_input - ours.curve("deletion", order)[1:]
        assert np.ptp(mine) > 0.1
        assert np.allclose(theirs, mine, atol=1e-5, rtol=1e-5)


# -- inputs that users get wrong, and the figure ------------------------------------------------

def test_bad_inputs_raise_one_line_errors():
    _, forward = _region_model()
    x = _pair_images()
    z = np.zeros_like(x[0])
    with pytest.raises(AvoXaiError, match="differ in shape"):
        faithfulness_of_frame(forward, x[0], x[1], z, z, z, z[:, :-1])
    with pytest.raises(AvoXaiError, match="unknown patch order"):
        faithfulness_of_frame(forward, x[0], x[1], z, z, z, z, orders=("best",))
    with pytest.raises(AvoXaiError, match="one value per pair"):
        evaluate_pairs(lambda p, c: c.flatten(1), x[:1, 0], x[:1, 1])
    with pytest.raises(AvoXaiError, match="no deletion curve"):
        faithfulness_of_frame(forward, x[0], x[1], z, z, z, z, steps=1, kinds=("insertion",),
                              orders=("morf",), replacements=("plain",)).curve("deletion", "morf")
    with pytest.raises(AvoXaiError, match="attributions"):
        infidelity(forward, (x[0], x[1]), (x[0],), n_perturb=2)


def test_figure_draws_both_kinds_with_road_dashed():
    from avo_xai.viz.faithfulness_plot import faithfulness_figure

    curves, _ = _region_curves(replacements=("plain", "road"), orders=("morf", "random"), steps=5, n_random=2)
    fig = faithfulness_figure({"avo / ig": curves, "again": curves}, title="toy")
    axes = fig.get_axes()
    assert len(axes) == 4 and axes[0].get_title() == "avo / ig: deletion" and axes[3].get_title() == "again: insertion"
    styles = {line.get_label().split(" (")[0]: line.get_linestyle() for line in axes[0].get_lines()}
    assert styles == {"morf plain": "-", "random plain": "-", "morf road": "--", "random road": "--"}
    morf = next(line for line in axes[0].get_lines() if line.get_label().startswith("morf plain"))
    assert np.allclose(morf.get_ydata(), curves.normalised("deletion", "morf"), equal_nan=True)
    raw = faithfulness_figure(curves, normalised=False).get_axes()
    assert raw[0].get_title() == "frame 5: deletion"
    assert np.allclose(raw[0].get_lines()[0].get_ydata(), curves.curve("deletion", "morf"))
