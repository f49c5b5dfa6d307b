"""The fitted placement (issue 37): fitted once per model from the integrand of a few frames, it
integrates a known function to its stated error, every evaluation (the fit's included) is
counted in completeness.csv, and it is kept beside the cache and used again."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.attribution.placement import (
    FittedPlacement,
    PlacementStore,
    ProfileAccumulator,
    fit_nodes,
    fit_placement,
)
from avo_xai.attribution.quadrature import RULES
from avo_xai.cli._options import RULE_NAMES
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.models.protocol import ModelCard, as_vo_model
from _pair_models import CountingPairModel

E2 = float(np.exp(-2.0))


def _known(kind: str, seed: int, n: int = 1500):
    """f_j(a) = exp(-2a) * k_j(a), j < n, with k_j kinked at a random t_j (more of them near the
    baseline, as the switching units of these networks are): a jump (``1 + s_j H(a - t_j)``, what
    a ReLU that switches puts into a gradient) or a kink (``|a - t_j|``). Its integral over [0, 1]
    in closed form."""
    rng = np.random.default_rng(seed)
    t, s = rng.beta(0.6, 1.6, n), rng.normal(size=n)
    if kind == "jump":
        def f(a):
            a = np.asarray(a, dtype=np.float64)[:, None]
            return np.exp(-2.0 * a) * (1.0 + s * (a > t))

        exact = (1.0 - E2) / 2.0 + s * (np.exp(-2.0 * t) - E2) / 2.0
    else:
        def f(a):
            a = np.asarray(a, dtype=np.float64)[:, None]
            return np.exp(-2.0 * a) * np.abs(a - t)

        exact = np.exp(-2.0 * t) / 2.0 + t / 2.0 - 0.25 - (1.0 - t) * E2 / 2.0 - E2 / 4.0
    return f, exact


def _fitted(kind: str) -> FittedPlacement:
    """A placement fitted on three other draws of the same kind of function (other frames)."""
    profiles = []
    for k, seed in enumerate((11, 12, 13)):
        g, _ = _known(kind, seed)
        acc = ProfileAccumulator(k)
        a, _ = fit_nodes()
        for start in range(0, len(a), 5):  # in batches, as the engine streams them
            acc.add(g(a[start:start + 5]))
        profiles.append(acc.profile())
    return fit_placement(profiles)


def _integrate(placement, f, **kw):
    calls = []

    def evaluate(alphas, weights, groups, n_groups):
        calls.append(len(alphas))
        v = f(alphas) * np.asarray(weights)[:, None]
        return [v[groups == g].sum(0) for g in range(n_groups)]

    total, estimate, points = placement.integrate(evaluate, np.linalg.norm, **kw)
    return total, estimate, points, sum(calls)


@pytest.mark.parametrize("kind", ["jump", "kink"])
def test_the_fitted_placement_integrates_a_smooth_times_kinked_function_to_its_stated_error(kind):
    f, exact = _known(kind, seed=0)
    # the closed form is right (a fine midpoint rule agrees)
    fine = (np.arange(40000) + 0.5) / 40000
    assert np.abs(sum(f(fine[k:k + 8000]).sum(0) for k in range(0, 40000, 8000)) / 40000 - exact).max() < 1e-4
    placement = _fitted(kind)
    spent = []
    for tol in (0.02, 0.01, 0.005):
        total, estimate, points, calls = _integrate(placement, f, tolerance=tol, max_steps=2000)
        true = float(np.linalg.norm(total - exact) / np.linalg.norm(exact))
        assert calls == points  # every point evaluated once, the estimate's included
        assert estimate <= tol  # it stopped because the estimate met the tolerance
        assert 0.5 <= estimate / true <= 2.0, (tol, estimate, true)  # the stated error is the error's size
        assert true <= 1.5 * tol, (tol, true)
        spent.append(points)
    assert spent[0] < spent[1] < spent[2]  # a smaller tolerance takes more points


def test_the_fit_puts_the_points_where_the_integrand_changes():
    jump = _fitted("jump")
    # the jumps crowd near the baseline: so do the points, and the density stays positive everywhere
    assert jump.density[0] > 2 * jump.density[-1] > 0
    a, dadu = jump.warp(np.linspace(0, 1, 101))
    assert a[0] == 0.0 and a[-1] == pytest.approx(1.0) and np.all(np.diff(a) > 0) and np.all(dadu > 0)
    # the midpoint rule in u of the cells is a rule on [0, 1]: its weights sum to 1
    b = 7
    assert sum(jump.cell_nodes(i / b, (i + 1) / b, 3)[1].sum() for i in range(b)) == pytest.approx(1.0, abs=2e-3)
    # a function without jumps needs fewer points for the same tolerance than one with them
    assert _fitted("kink").cells_for(0.01) < jump.cells_for(0.01)
    # without a tolerance: the cells asked for, 3 points each
    f, _ = _known("jump", 0)
    assert _integrate(jump, f, cells=5)[2] == 15


def test_the_rule_names_agree():
    assert set(RULE_NAMES) == {"auto", *RULES}


def Softplus() -> CountingPairModel:
    """A kinked integrand: relu(s - 0.2) + 0.1 s of a linear map s of the pair."""
    return CountingPairModel(lambda s: torch.nn.functional.relu(s - 0.2) + 0.1 * s)


def test_the_generic_path_counts_the_fit_and_every_refinement(kitti_mini, tmp_path):
    net = Softplus()
    model = as_vo_model(net, "softplus")
    card = ModelCard(kind="test", arch="softplus", path=None, sha256="2" * 64, input_size=net.input_size)
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(0, 7), net.input_size, progress=False)
    settings = AttributionSettings(target="tz", tolerance=0.02, rule="fitted")
    store = tmp_path / "cache"
    engine = SequenceExplainer(model, card, settings, name="softplus")
    result = engine.explain(stack, range(3, 7), cache=AttributionCache(store), progress=False)
    counts = [f.gradient_evaluations for f in result.frames]
    assert sum(counts) == sum(net.passes) > 0
    fit = 3 * len(fit_nodes()[0])  # three fit frames of 108 points, counted on the first frame computed
    assert counts[0] == fit + result.frames[0].steps and counts[1:] == [f.steps for f in result.frames[1:]]
    # kept beside the cache under the model's key; a second engine loads it and fits nothing
    files = list((store / "placements").glob("*.placement.json"))
    assert len(files) == 1 and json.loads(files[0].read_text())["key"]["sha256"] == "2" * 64
    net.passes.clear()
    again = SequenceExplainer(model, card, settings, name="softplus")
    fresh = again.explain(stack, range(3, 7), progress=False, cache=AttributionCache(tmp_path / "other"))
    assert [f.gradient_evaluations for f in fresh.frames][0] == fit + fresh.frames[0].steps  # another store: fitted again
    net.passes.clear()
    third = SequenceExplainer(model, card, settings, name="softplus")
    third.prepare_placement(stack, range(3, 7), store=PlacementStore(store / "placements"))
    assert third.placement == engine.placement and not net.passes  # loaded, not fitted
    # the attribution cache's key holds the placement: another placement, another key
    assert AttributionCache._model_key(third, stack) == AttributionCache._model_key(engine, stack)
    third.use_placement(FittedPlacement(density=(1.0,) * 16, error_constant=0.3, estimate_factor=0.3))
    assert AttributionCache._model_key(third, stack) != AttributionCache._model_key(engine, stack)
    # weights changed in memory under the same checkpoint record (the sanity check's randomised
    # copies): another key, so the trained model's placement is neither used nor overwritten
    trained_key = engine.placement_key()
    with torch.no_grad():
        net.w.mul_(1.5)
    changed = SequenceExplainer(model, card, settings, name="softplus")
    assert changed.placement_key() != trained_key
    assert {k: v for k, v in changed.placement_key().items() if k != "weights"} == \
        {k: v for k, v in trained_key.items() if k != "weights"}


@pytest.mark.filterwarnings("ignore:.*completeness")
def test_completeness_csv_counts_what_a_forward_hook_counts_with_the_fitted_placement(kitti_mini, tiny_checkpoints,
                                                                                      tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    rows: list[int] = []

    def hook(module, inputs, output):  # the head of the frozen step, where gradients flow to the pair
        if isinstance(module, torch.nn.Linear) and module.out_features == 6 and torch.is_grad_enabled() \
                and inputs[0].requires_grad:
            rows.append(len(inputs[0]))

    def run(out):
        rows.clear()
        handle = torch.nn.modules.module.register_module_forward_hook(hook)
        try:
            assert main(["saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", str(kitti_mini), "--models",
                         str(tiny_checkpoints["avo"]), "--rule", "fitted", "--tolerance", "0.05", "--no-cache",
                         "--out", str(out)]) == 0
        finally:
            handle.remove()
        return pd.read_csv(out / "completeness.csv")

    first = run(tmp_path / "first")
    assert int(first["gradient_evaluations"].sum()) == sum(rows) > 0
    assert "the model's fitted placement" in capsys.readouterr().out
    assert first["gradient_evaluations"].iloc[0] > 2 * len(fit_nodes()[0])  # the fit (two frames), on the first
    assert list(first["gradient_evaluations"])[1:] == list(first["steps"])[1:]
    # kept in the cache folder (--no-cache skips attributions, not the placement) for the next run
    assert len(list((tmp_path / "cache" / "attributions" / "placements").glob("*.placement.json"))) == 1


def test_an_unknown_rule_is_a_one_line_error(kitti_mini, tiny_checkpoints, tmp_path, capsys):
    rc = main(["saliency", "--seq", "06", "--frames", "3:4", "--kitti-root", str(kitti_mini), "--models",
               str(tiny_checkpoints["avo"]), "--rule", "simpson", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc != 0 and "'simpson' is not one of 'auto', 'gausslegendre', 'nested', 'fitted'" in err
    assert not (tmp_path / "o").exists()
