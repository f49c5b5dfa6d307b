"""Model-parameter randomisation sanity checks (avo_xai.trust.sanity) and their figures."""

from __future__ import annotations

import cv2
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from avo_xai.attribution.engine import AttributionSettings
from avo_xai.data.kitti import KittiOdometry
from avo_xai.errors import AvoXaiError
from avo_xai.inference.frames import FrameStack
from avo_xai.models import CONFIGS, VONet
from avo_xai.models.vonet import zoo
from avo_xai.trust.sanity import (
    cascade_stages,
    cascading_randomisation,
    ig_explainer,
    map_ssim,
    randomised,
    rank_correlation,
)
from avo_xai.viz.sanity_plot import sanity_figure, stage_order, stage_tiles

matplotlib.use("Agg")

IG_FRAMES = range(3, 6)  # three real frame pairs of kitti_mini
ENCODER = ["conv6_1", "conv6", "conv5_1", "conv5", "conv4_1", "conv4", "conv3_1", "conv3", "conv2", "conv1"]


def _tiny(arch: str, seed: int = 0) -> VONet:
    torch.manual_seed(seed)
    return VONet(arch, CONFIGS["tiny"]).eval()


def _state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _stage_keys(model: nn.Module, modules: list[nn.Module]) -> set[str]:
    names = {id(m): n for n, m in model.named_modules()}
    prefixes = [names[id(m)] + "." for m in modules]
    return {k for k in model.state_dict() if any(k.startswith(p) for p in prefixes)}


@pytest.fixture(scope="module")
def zoo_stacks(kitti_mini):
    seq = KittiOdometry(kitti_mini).sequence("06")
    out = {}
    for name in ("avo", "deepvo"):
        model, ckpt = zoo.load(name)
        out[name] = model, ckpt, FrameStack.load(seq, range(0, IG_FRAMES.stop), ckpt.input_size, progress=False)
    return out


def _gradient_explain(frames: torch.Tensor):
    """A cheap real method: |d trans_norm / d pair| summed over channels, per pair."""
    def explain(model: nn.Module) -> np.ndarray:
        x = frames.clone().requires_grad_(True)
        xi, _ = model(x[None])
        xi[0, :, :3].norm(dim=1).sum().backward()
        return x.grad.abs().sum(1).numpy()
    return explain


def _edge_explain(frames: torch.Tensor):
    """A method that ignores the model: the Sobel gradient magnitude of the current frame."""
    gray = frames[:, 3:].mean(1).numpy().astype(np.float32)

    def explain(model: nn.Module) -> np.ndarray:
        return np.stack([np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)) for g in gray])
    return explain


# -- stages ------------------------------------------------------------------------------------

@pytest.mark.parametrize("arch", ["avo", "deepvo"])
def test_stage_order_from_the_head_to_conv1(arch):
    model = _tiny(arch)
    stages = cascade_stages(model)
    expected = ["head", "lstm"] + (["attention"] if arch == "avo" else []) + ENCODER
    assert [name for name, _ in stages] == expected
    assert stages[0][1] == [model.head] and stages[-1][1] == [model.encoder.conv1]
    assert all(len(mods) == 1 for _, mods in stages)


def test_generic_module_stages_are_its_parameterised_leaves_in_reverse():
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU(), nn.BatchNorm2d(4), nn.Flatten(), nn.Linear(4, 2))
    stages = cascade_stages(model)
    assert [name for name, _ in stages] == ["4", "2", "0"]
    assert [mods[0] for _, mods in stages] == [model[4], model[2], model[0]]
    with pytest.raises(AvoXaiError, match="torch module"):
        cascade_stages(object())
    with pytest.raises(AvoXaiError, match="no parameterised layers"):
        cascade_stages(nn.ReLU())


# -- randomised copies -------------------------------------------------------------------------

@pytest.mark.parametrize("arch", ["avo", "deepvo"])
def test_randomised_copy_changes_only_the_stages_asked(arch):
    model, _ = zoo.load(arch)  # trained: every tensor of a stage has something to lose
    before = _state(model)
    stages = cascade_stages(model)
    for upto in (0, 2, len(stages) - 1):
        for independent in (False, True):
            copy_ = randomised(model, stages, upto, seed=3, independent=independent)
            chosen = [upto] if independent else range(upto + 1)
            asked = set().union(*(_stage_keys(model, stages[k][1]) for k in chosen))
            after = copy_.state_dict()
            for key, value in before.items():
                if key in asked and value.is_floating_point():
                    assert not torch.equal(after[key], value), (upto, independent, key)
                elif key not in asked:
                    assert torch.equal(after[key], value), (upto, independent, key)
    for key, value in _state(model).items():  # the original is untouched
        assert torch.equal(value, before[key]), key


def test_randomised_is_seeded_and_a_stage_gets_the_same_weights_everywhere():
    model = _tiny("avo")
    stages = cascade_stages(model)
    a, b = randomised(model, stages, 4, seed=7), randomised(model, stages, 4, seed=7)
    c = randomised(model, stages, 4, seed=8)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["lstm.weight_ih_l0"], sc["lstm.weight_ih_l0"])
    only = randomised(model, stages, 1, seed=7, independent=True).state_dict()
    assert torch.equal(only["lstm.weight_hh_l1"], sa["lstm.weight_hh_l1"])
    assert torch.equal(only["head.weight"], model.state_dict()["head.weight"])


def test_randomised_refuses_bad_stages():
    model = _tiny("deepvo")
    stages = cascade_stages(model)
    with pytest.raises(AvoXaiError, match="out of range"):
        randomised(model, stages, len(stages), seed=0)
    with pytest.raises(AvoXaiError, match="not part of the model"):
        randomised(model, [("foreign", [nn.Linear(2, 2)])], 0, seed=0)
    with pytest.raises(AvoXaiError, match="torch module"):
        randomised(object(), stages, 0, seed=0)
    with pytest.raises(AvoXaiError, match="no stages"):
        cascading_randomisation(model, lambda m: np.ones((1, 8, 8)), stages=[])


# -- the check ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["avo", "deepvo"])
def test_reinitialising_every_layer_lowers_rank_correlation_below_head_only(zoo_stacks, name):
    model, ckpt, stack = zoo_stacks[name]
    stages = cascade_stages(model)
    two = [stages[0], ("all", [m for _, mods in stages for m in mods])]  # head only, then every layer
    result = cascading_randomisation(model, ig_explainer(ckpt, stack, IG_FRAMES, AttributionSettings(steps=8)), stages=two)
    s = result.summary().set_index("stage")
    assert s.loc["all", "spearman_mean"] < s.loc["head", "spearman_mean"]
    assert s.loc["head", "spearman_mean"] < 0.95  # re-initialising the head alone already changes the maps
    assert not result.flagged()  # a real method on a real model passes


def test_model_blind_method_is_flagged(zoo_stacks):
    model, _, stack = zoo_stacks["deepvo"]
    blind = cascading_randomisation(model, _edge_explain(stack.model_pairs(model, IG_FRAMES.start, IG_FRAMES.stop)))
    assert blind.stages == [n for n, _ in cascade_stages(model)]
    assert len(blind.table) == len(blind.stages) * len(IG_FRAMES)
    assert blind.flagged()
    assert blind.table["spearman"].min() > 0.999 and blind.table["ssim"].min() > 0.999
    assert not blind.flagged(threshold=1.0)


def test_cascade_is_deterministic_and_keeps_its_maps():
    model = _tiny("avo", seed=1)
    frames = torch.rand(3, 6, *CONFIGS["tiny"].input_size) - 0.5
    explain = _gradient_explain(frames)
    a = cascading_randomisation(model, explain, seed=2)
    b = cascading_randomisation(model, explain, seed=2)
    pd.testing.assert_frame_equal(a.table, b.table)
    assert list(a.table.columns) == ["stage_index", "stage", "frame", "spearman", "ssim"]
    assert a.trained_maps.shape == (3, *CONFIGS["tiny"].input_size)
    assert len(a.stage_maps) == len(a.stages) and a.stage_maps[0].shape == a.trained_maps.shape
    np.testing.assert_allclose(a.trained_maps, explain(model), rtol=1e-5)
    ind = cascading_randomisation(model, explain, seed=2, independent=True, keep_maps=False)
    assert ind.variant == "independent" and ind.stage_maps is None
    # stage 0 is the same model in both variants
    pd.testing.assert_frame_equal(ind.table[ind.table.stage_index == 0], a.table[a.table.stage_index == 0])
    with pytest.raises(AvoXaiError, match="cascading variant"):
        ind.flagged()


def test_trust_rows_and_summary():
    model = _tiny("deepvo")
    frames = torch.rand(2, 6, *CONFIGS["tiny"].input_size) - 0.5
    result = cascading_randomisation(model, _gradient_explain(frames))
    rows = result.to_frame("deepvo", "grad")
    assert list(rows.columns) == ["model", "method", "check", "metric", "stage", "value"]
    assert set(rows["check"]) == {"cascading_randomisation"}
    assert len(rows) == 2 * len(result.stages)
    assert list(rows[rows.metric == "spearman"]["stage"]) == result.stages
    means = result.table.groupby("stage")["ssim"].mean()
    for _, r in rows[rows.metric == "ssim"].iterrows():
        assert r["value"] == pytest.approx(means[r["stage"]])
    sd = result.summary().set_index("stage")["spearman_sd"]
    assert sd["conv1"] == pytest.approx(result.table[result.table.stage == "conv1"]["spearman"].std())


def test_explain_output_is_checked():
    model = _tiny("deepvo")
    with pytest.raises(AvoXaiError, match=r"\(N, H, W\)"):
        cascading_randomisation(model, lambda m: np.zeros((8, 8)))
    with pytest.raises(AvoXaiError, match="constant"):
        cascading_randomisation(model, lambda m: np.ones((2, 8, 8)))
    calls = []

    def shrinking(m):
        calls.append(m)
        return np.random.default_rng(len(calls)).random((2, 8, 8 if len(calls) == 1 else 9))
    with pytest.raises(AvoXaiError, match="same size"):
        cascading_randomisation(model, shrinking)


def test_map_similarities():
    rng = np.random.default_rng(0)
    a = rng.random((20, 30))
    assert rank_correlation(a, np.exp(3 * a)) == pytest.approx(1.0)
    assert rank_correlation(a, -a) == pytest.approx(-1.0)
    assert rank_correlation(a, np.zeros_like(a)) == 0.0
    assert map_ssim(a, 5 * a + 2) == pytest.approx(1.0)  # each map is scaled to [0, 1] first
    assert map_ssim(a, rng.random((20, 30))) < 0.3
    with pytest.raises(AvoXaiError, match="too small"):
        map_ssim(a[:2], a[:2])


# -- figures -----------------------------------------------------------------------------------

def test_sanity_figure_and_tiles():
    frames = torch.rand(2, 6, *CONFIGS["tiny"].input_size) - 0.5
    results = {arch: cascading_randomisation(_tiny(arch), _gradient_explain(frames)) for arch in ("deepvo", "avo")}
    table = pd.concat([r.to_frame(arch, "grad") for arch, r in results.items()], ignore_index=True)
    order = stage_order(table)
    assert order == ["head", "lstm", "attention"] + ENCODER
    fig = sanity_figure(table, title="tiny")
    ax_s, ax_ssim = fig.axes[:2]
    assert len(ax_s.lines) == 2 + 1  # two models plus the zero line
    assert [t.get_text() for t in ax_s.get_xticklabels()] == order
    deepvo_line = ax_s.lines[0]
    deepvo_rows = table[(table.model == "deepvo") & (table.metric == "spearman")]
    np.testing.assert_allclose(deepvo_line.get_ydata(), deepvo_rows["value"])
    assert list(deepvo_line.get_xdata()) == [order.index(s) for s in results["deepvo"].stages]
    assert len(ax_ssim.lines) == 2 + 1 and ax_ssim.get_ylabel() == "SSIM"
    plt.close(fig)
    with pytest.raises(AvoXaiError, match="columns"):
        sanity_figure(table.drop(columns="metric"))
    r = results["avo"]
    tile = stage_tiles(r.trained_maps, r.stage_maps, r.stages, frame=1, show=[0, len(r.stages) - 1])
    h, w = CONFIGS["tiny"].input_size
    assert tile.dtype == np.uint8 and tile.shape[2] == 3 and tile.shape[1] == 3 * w + 2 * 6
    assert tile.shape[0] > h
    with pytest.raises(AvoXaiError, match="out of range"):
        stage_tiles(r.trained_maps, r.stage_maps, r.stages, frame=5)
