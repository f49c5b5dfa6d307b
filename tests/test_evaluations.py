"""Every gradient evaluation counted (issue 27): the count a frame records equals the forward and
backward passes of the pair the engine made, every round of --tolerance included."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.models.protocol import ModelCard, as_vo_model
from avo_xai.models.registry import load_model
from _pair_models import CountingPairModel


def Softplus() -> CountingPairModel:
    """tz from a softplus of a linear map of the pair."""
    return CountingPairModel(torch.nn.functional.softplus)


def _stack(kitti_mini, size):
    return FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(0, 6), size, progress=False)


def test_the_generic_path_counts_each_forward_and_backward_of_every_round(kitti_mini):
    net = Softplus()
    model = as_vo_model(net, "softplus")
    card = ModelCard(kind="test", arch="softplus", path=None, sha256="0" * 64, input_size=net.input_size)
    stack = _stack(kitti_mini, net.input_size)
    cases = [(AttributionSettings(steps=12), 12),
             # Gauss-Legendre doubling: 4 + 8 + 16 + 32, every round counted, not the last alone
             (AttributionSettings(steps=4, tolerance=1e-9, max_steps=32, rule="gausslegendre"), 60),
             # the nested rule's levels 4, 12, 36 reuse each other: 36 evaluations for 36 points
             (AttributionSettings(steps=4, tolerance=1e-9, max_steps=40, rule="nested"), 36)]
    for settings, per_frame in cases:
        net.passes.clear()
        result = SequenceExplainer(model, card, settings, name="softplus").explain(stack, range(3, 5), progress=False)
        assert sum(f.gradient_evaluations for f in result.frames) == sum(net.passes) > 0
        assert [f.gradient_evaluations for f in result.frames] == [per_frame, per_frame]


@pytest.mark.filterwarnings("ignore:.*completeness")
def test_the_fast_path_counts_the_passes_its_frozen_step_makes(kitti_mini, tiny_checkpoints):
    model, ckpt = load_model(str(tiny_checkpoints["avo"]))
    engine = SequenceExplainer(model, ckpt, AttributionSettings(steps=10), name="avo")
    assert engine.fast
    rows = []
    original = engine.step.lstm_step

    def counted(f, h, c):
        if torch.is_grad_enabled() and f.requires_grad:
            rows.append(len(f))
        return original(f, h, c)

    engine.step.lstm_step = counted
    result = engine.explain(_stack(kitti_mini, tuple(ckpt.input_size)), range(2, 5), progress=False)
    assert [f.gradient_evaluations for f in result.frames] == [10, 10, 10] and sum(rows) == 30


def test_completeness_csv_and_the_summary_line_carry_the_count(kitti_mini, tiny_checkpoints, tmp_path, capsys):
    out = tmp_path / "sal"
    assert main(["saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", str(kitti_mini), "--models",
                 str(tiny_checkpoints["avo"]), "--steps", "6", "--no-cache", "--out", str(out)]) == 0
    assert "6.0 gradient evaluations a frame" in capsys.readouterr().out
    comp = pd.read_csv(out / "completeness.csv")
    assert list(comp["gradient_evaluations"]) == [6, 6]
    assert comp.columns.get_loc("gradient_evaluations") == comp.columns.get_loc("steps") + 1


class Ramps(torch.nn.Module):
    """tz = sum_j softplus(k (w_j . pair + beta_j)) / k: many sharp ramps, each switching at its own
    point of the path, like the units of a ReLU network; IG has a closed form."""

    input_size = (16, 48)
    context = "none"

    def __init__(self, terms: int = 2000, sharpness: float = 1000.0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(3)
        self.w = torch.nn.Parameter(torch.randn(terms, 6, 16, 48, generator=g, dtype=torch.float64) * 0.02)
        self.beta = torch.nn.Parameter(torch.randn(terms, generator=g, dtype=torch.float64) * 0.3)
        self.k = sharpness

    def forward_pair(self, pair: torch.Tensor) -> torch.Tensor:
        z = torch.einsum("bchw,jchw->bj", pair.double(), self.w) + self.beta
        return (torch.nn.functional.softplus(self.k * z) / self.k).sum(1)

    def step(self, pair, state):
        tz = self.forward_pair(pair).to(pair.dtype)
        zero = torch.zeros_like(tz)
        return torch.stack([zero, zero, tz, zero, zero, zero], 1), None

    def exact_ig(self, pair: torch.Tensor, base: torch.Tensor) -> torch.Tensor:
        """(x - b) * sum_j w_j * (sp(k c1) - sp(k c0)) / (k (c1 - c0)), c the unit's input."""
        sp = torch.nn.functional.softplus
        c0 = torch.einsum("chw,jchw->j", base.double(), self.w) + self.beta
        c1 = torch.einsum("chw,jchw->j", pair.double(), self.w) + self.beta
        mean_slope = (sp(self.k * c1) - sp(self.k * c0)) / (self.k * (c1 - c0))
        return (pair.double() - base.double()) * torch.einsum("j,jchw->chw", mean_slope, self.w)


def _ramps_case(kitti_mini, terms: int, sharpness: float):
    net = Ramps(terms, sharpness)
    model = as_vo_model(net, "ramps")
    card = ModelCard(kind="test", arch="ramps", path=None, sha256="1" * 64, input_size=net.input_size)
    stack = _stack(kitti_mini, net.input_size)
    images = stack.images(2, 4)
    pair, base = torch.cat([images[0], images[1]]) - 0.5, torch.full((6, 16, 48), -0.5)  # black baseline
    with torch.no_grad():
        exact = net.exact_ig(pair, base).numpy()

    def run(**settings):
        fa = SequenceExplainer(model, card, AttributionSettings(target="tz", **settings), name="ramps").explain(
            stack, range(3, 4), progress=False).frames[0]
        got = np.concatenate([fa.prev, fa.cur]).astype(np.float64)
        return fa, float(np.linalg.norm(got - exact) / np.linalg.norm(exact))

    return run


def test_the_nested_rule_estimates_its_error_and_meets_a_tolerance(kitti_mini):
    from avo_xai.attribution.quadrature import NestedMidpoint

    # sharp ramps (the kinks of a ReLU network): the estimate is within a factor 2 of the truth
    run = _ramps_case(kitti_mini, 2000, 1000.0)
    for level in (1, 2, 3):  # 12, 36, 108 points
        n = NestedMidpoint().level_size(level)
        fa, err = run(steps=n, rule="nested")
        assert fa.steps == n and fa.gradient_evaluations == n
        assert 0.5 <= fa.quadrature_error / err <= 2.0, (n, fa.quadrature_error, err)
    for tol in (0.02, 0.005):
        fa, err = run(steps=4, tolerance=tol, max_steps=1000, rule="nested")
        assert fa.quadrature_error <= tol and err <= tol, (tol, fa.steps, err)
    # the nested rule is no worse than Gauss-Legendre at the same count
    assert run(steps=36, rule="nested")[1] <= 1.5 * run(steps=36)[1]
    # smooth ramps: the error falls faster than 1/n, and the estimate stays above it (conservative)
    smooth = _ramps_case(kitti_mini, 300, 60.0)
    for n in (12, 36):
        fa, err = smooth(steps=n, rule="nested")
        assert err <= fa.quadrature_error <= 5 * err, (n, fa.quadrature_error, err)


def test_the_cache_key_changes_with_the_rule_and_its_points(tiny_checkpoints, kitti_mini, monkeypatch):
    from avo_xai.attribution import quadrature
    from avo_xai.attribution.cache import AttributionCache

    model, ckpt = load_model(str(tiny_checkpoints["avo"]))
    stack = _stack(kitti_mini, tuple(ckpt.input_size))

    def key(settings):
        return AttributionCache._model_key(SequenceExplainer(model, ckpt, settings, name="avo"), stack)

    plain, tol = key(AttributionSettings(steps=4)), key(AttributionSettings(steps=4, tolerance=0.01, rule="nested"))
    gl_tol = key(AttributionSettings(steps=4, tolerance=0.01, rule="gausslegendre"))
    assert len({plain, tol, gl_tol}) == 3
    assert key(AttributionSettings(steps=4, rule="gausslegendre")) == plain  # the default's keys stay
    original = quadrature.NestedMidpoint
    monkeypatch.setattr(quadrature, "NestedMidpoint", lambda: original(power=2.0))
    assert key(AttributionSettings(steps=4, tolerance=0.01, rule="nested")) != tol  # other points, another key
