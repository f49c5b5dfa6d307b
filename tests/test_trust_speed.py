"""The trust checks at the engine's speed (issue 27): the batched, shared deletion / insertion
curves equal the curves computed one pair at a time, map by map; the faithfulness check's bar
says when ROAD's imputation runs; the randomisation cascade of several methods runs one context
pass per randomised model and finds what the cascade of each method alone finds."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch
from scipy import ndimage

from avo_xai.trust.curves import (
    KINDS,
    ORDERS,
    PatchGrid,
    faithfulness_of_frame,
    faithfulness_of_maps,
    patch_order,
)
from avo_xai.trust.road import _unanchored, noisy_linear_imputation

H, W, PATCH = 24, 40, 8


def _images(seed: int, scale: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    smooth = ndimage.gaussian_filter(rng.uniform(0, 1, (2, 3, H, W)), (0, 0, 2, 2))
    return (scale * (smooth - smooth.min()) / np.ptp(smooth)).astype(np.float32)


class _Forward:
    """A nonlinear F of both images, row by row in float64 (so that a pair's value does not depend
    on the batch it is in), counting its calls and rows."""

    def __init__(self) -> None:
        g = np.random.default_rng(20)
        self.weight = g.normal(size=(2, 3, H, W))
        self.calls: list[int] = []

    def value(self, prev: np.ndarray, cur: np.ndarray) -> float:
        a = (prev.astype(np.float64) * self.weight[0]).sum() / 40
        c = (cur.astype(np.float64) * self.weight[1]).sum() / 40
        return float(np.tanh(a) + c ** 2 + 0.3 * a * c)

    def __call__(self, prev: torch.Tensor, cur: torch.Tensor) -> torch.Tensor:
        self.calls.append(len(prev))
        return torch.tensor([self.value(p.numpy(), c.numpy()) for p, c in zip(prev, cur)], dtype=torch.float64)


def _one_pair_at_a_time(value, x, b, attr, by, *, steps, n_random, seed, sigma=0.01, replacements=("plain", "road")):
    """The curves as defined: every point's pair built on its own (ROAD by the public
    noisy_linear_imputation, the curve's own seeded noise) and evaluated alone."""
    grid = PatchGrid(x.shape[2], x.shape[3], PATCH)
    relevance = grid.relevance(attr, by)
    counts = np.unique(np.rint(np.linspace(0, grid.n, steps + 2)).astype(np.int64))
    perm_rng = np.random.default_rng(seed)
    orderings = {o: ([patch_order(relevance, o, perm_rng) for _ in range(n_random)] if o == "random"
                     else [patch_order(relevance, o)]) for o in ORDERS}
    out = {}
    for ki, kind in enumerate(KINDS):
        for ri, replacement in enumerate(replacements):
            for oi, order in enumerate(ORDERS):
                runs = []
                for j, ordering in enumerate(orderings[order]):
                    rng = np.random.default_rng([seed, ki, ri, oi, j])
                    values = []
                    for c in counts:
                        changed = grid.mask(ordering[:c])
                        removed = changed if kind == "deletion" else ~changed
                        if replacement == "plain":
                            pair = np.where(removed[:, None], b, x)
                        elif not (~removed).any():
                            values.append(np.nan)
                            continue
                        else:
                            pair = [noisy_linear_imputation(x[i], removed[i], sigma, rng, fallback=b[i]) for i in range(2)]
                        values.append(value(pair[0], pair[1]))
                    runs.append(values)
                out[(kind, order, replacement)] = np.mean(runs, axis=0)
    return out


def _maps():
    g = np.random.default_rng(9)
    return {"signed": (g.normal(size=(3, H, W)), g.normal(size=(3, H, W)), "signed"),
            "abs": (g.normal(size=(3, H, W)), g.normal(size=(3, H, W)), "abs"),
            "other": (g.normal(size=(3, H, W)), g.normal(size=(3, H, W)), "signed")}


@pytest.mark.parametrize("batch", [5, 32])
def test_batched_curves_of_several_maps_equal_the_curves_one_pair_at_a_time(batch):
    x, b = _images(1), _images(2, 0.3)
    forward = _Forward()
    maps = _maps()
    found = faithfulness_of_maps(forward, x[0], x[1], b[0], b[1], maps, frame=4, patch=PATCH, steps=6, n_random=3,
                                 seed=7, batch=batch)
    assert list(found) == list(maps)
    for name, (ap, ac, by) in maps.items():
        expected = _one_pair_at_a_time(forward.value, x, b, np.stack([ap, ac]), by, steps=6, n_random=3, seed=7)
        got = found[name]
        assert list(got.curves) == list(expected)  # the layout of the tables: kind, replacement, order
        for key, want in expected.items():
            assert np.array_equal(np.isnan(got.curves[key]), np.isnan(want)), key
            tol = 1e-12 if key[2] == "plain" else 1e-6
            assert np.allclose(got.curves[key], want, rtol=0, atol=tol, equal_nan=True), key
        assert got.f_input == pytest.approx(forward.value(x[0], x[1]), abs=1e-12)
        assert got.f_baseline == pytest.approx(forward.value(b[0], b[1]), abs=1e-12)
    # all of it in calls of at most `batch` pairs, far fewer pairs than one per point
    unshared = len(maps) * 2 * 2 * (2 + 3) * len(found["signed"].counts) + 2 * len(maps)
    assert max(forward.calls) <= batch and sum(forward.calls) < 0.6 * unshared


def test_one_map_at_a_time_equals_all_maps_at_once():
    x, b = _images(3), _images(4, 0.3)
    forward = _Forward()
    maps = _maps()
    together = faithfulness_of_maps(forward, x[0], x[1], b[0], b[1], maps, frame=2, patch=PATCH, steps=5, n_random=2,
                                    seed=1)
    for name, (ap, ac, by) in maps.items():
        alone = faithfulness_of_frame(forward, x[0], x[1], b[0], b[1], ap, ac, frame=2, patch=PATCH, steps=5,
                                      n_random=2, seed=1, by=by)
        assert alone.auc_table().equals(together[name].auc_table())
        for key in alone.curves:
            assert np.array_equal(alone.curves[key], together[name].curves[key], equal_nan=True)
        assert all(np.array_equal(alone.random_std[k], together[name].random_std[k], equal_nan=True)
                   for k in alone.random_std)


def test_batched_curves_of_a_real_model_equal_one_pair_at_a_time(tiny_checkpoints, kitti_mini):
    """The tiny AVO's curves, batched 32 pairs a call, against every pair evaluated alone: the
    same up to float32 rounding (a pair's value can change in the last bits with its batch)."""
    from avo_xai.attribution.explained import ExplainedFunction
    from avo_xai.attribution.targets import TranslationNorm
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.models.vonet.checkpoint import load_checkpoint

    model = load_checkpoint(tiny_checkpoints["avo"]).build_model()
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(0, 2), (32, 104), progress=False)
    img = stack.images(0, 2).numpy()
    x = img.astype(np.float32)
    b = ndimage.gaussian_filter(x, (0, 0, 4, 4)).astype(np.float32)
    forward = ExplainedFunction(model, TranslationNorm(), model.zero_state(1, torch.from_numpy(x[:1])))

    def value(prev, cur):
        with torch.no_grad():
            return float(forward(torch.from_numpy(np.asarray(prev, np.float32))[None],
                                 torch.from_numpy(np.asarray(cur, np.float32))[None])[0])

    attr = np.random.default_rng(3).normal(size=(2, 3, 32, 104)).astype(np.float32)
    got = faithfulness_of_maps(forward, x[0], x[1], b[0], b[1], {"m": (attr[0], attr[1], "signed")}, frame=1,
                               patch=PATCH, steps=4, n_random=2, seed=5, batch=32)["m"]
    expected = _one_pair_at_a_time(value, x, b, attr, "signed", steps=4, n_random=2, seed=5)
    for key, want in expected.items():
        assert np.array_equal(np.isnan(got.curves[key]), np.isnan(want)), key
        assert np.allclose(got.curves[key], want, rtol=1e-5, atol=1e-6, equal_nan=True), key


def test_unanchored_pixels_are_those_of_a_wholly_removed_image():
    """The shortcut of _unanchored against labelling the removed regions."""
    eight = np.ones((3, 3), bool)

    def by_labels(removed):
        labels, n = ndimage.label(removed, structure=eight)
        border = removed & ndimage.binary_dilation(~removed, structure=eight)
        anchored = np.zeros(n + 1, bool)
        anchored[np.unique(labels[border])] = True
        anchored[0] = True
        return ~anchored[labels]

    g = np.random.default_rng(0)
    masks = [g.uniform(size=(13, 17)) < p for p in (0.1, 0.5, 0.9, 0.99)]
    masks += [np.ones((13, 17), bool), np.zeros((13, 17), bool), PatchGrid(24, 40, 8).mask(g.permutation(30)[:14])[0]]
    ring = np.ones((9, 9), bool)
    ring[4, 4] = False  # one known pixel inside
    masks.append(ring)
    for removed in masks:
        assert np.array_equal(_unanchored(removed), by_labels(removed))


# -- the faithfulness check ----------------------------------------------------------------------------

class _Bar:
    """Records what a progress bar was told."""

    made: list = []

    def __init__(self, *args, **kwargs) -> None:
        self.desc, self.postfixes, self.n = kwargs.get("desc", ""), [], 0
        _Bar.made.append(self)

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfixes.append(s)

    def update(self, n: int = 1) -> None:
        self.n += n

    def close(self) -> None:
        pass


def _check_context(progress: bool):
    """A trust context of the faithfulness check without a model: F is :class:`_Forward`."""
    from avo_xai.attribution.result import FrameAttribution
    from avo_xai.trust.base import TrustSettings

    frames = range(3, 8)
    images = {t: _images(t) for t in range(2, 8)}
    base = {t: _images(100 + t, 0.3) for t in frames}
    forward = _Forward()
    attributions = {}
    for m, method in enumerate(("ig", "saliency")):
        g = np.random.default_rng(m)
        fas = [FrameAttribution(frame=t, prev=g.normal(size=(3, H, W)).astype(np.float32),
                                cur=g.normal(size=(3, H, W)).astype(np.float32), f_input=1.0, f_baseline=0.0,
                                delta=0.0, steps=4) for t in frames]
        attributions[method] = SimpleNamespace(frames=fas, signed=method == "ig")
    trust = TrustSettings(patch=PATCH, curve_steps=4, n_random=2, road_every=3, infidelity_every=100)
    return SimpleNamespace(
        name="toy", trust=trust, attributions=attributions, progress=progress, frames=frames,
        function=lambda t: forward, pair_forward=lambda t: forward,
        images=lambda t: tuple(torch.from_numpy(a)[None] for a in images[t]),
        baselines=lambda t: tuple(torch.from_numpy(a)[None] for a in base[t])), forward


def test_the_faithfulness_bar_says_when_road_imputes(monkeypatch):
    import avo_xai.trust.faithfulness as faithfulness

    _Bar.made = []
    monkeypatch.setattr(faithfulness, "tqdm", _Bar)
    ctx, _ = _check_context(progress=True)
    faithfulness.FaithfulnessCheck().run(ctx)
    bar = next(b for b in _Bar.made if b.desc == "faithfulness toy")
    assert bar.n == 5  # a step per frame, every method at once
    # ROAD on frames 3 and 6 (every 3rd of 3..7): named while it imputes, with the pairs done
    assert any(p.startswith("ROAD imputation, frame 1/2") for p in bar.postfixes)
    assert any(p.startswith("ROAD imputation, frame 2/2: ") and p.endswith(" pairs") for p in bar.postfixes)
    assert bar.postfixes[-1].startswith("ROAD 2/2 frames, ")


def test_the_faithfulness_check_equals_each_method_on_its_own():
    """The check, frame by frame with the methods together, against the former loop: method by
    method and frame by frame through faithfulness_of_frame."""
    from avo_xai.trust.faithfulness import FaithfulnessCheck

    ctx, _ = _check_context(progress=False)
    found = FaithfulnessCheck().run(ctx)
    trust = ctx.trust
    tables = []
    for method, result in ctx.attributions.items():
        for k, fa in enumerate(result.frames):
            prev, cur = ctx.images(fa.frame)
            bp, bc = ctx.baselines(fa.frame)
            c = faithfulness_of_frame(ctx.function(fa.frame), prev[0], cur[0], bp[0], bc[0], fa.prev, fa.cur,
                                      frame=fa.frame, patch=trust.patch, steps=trust.curve_steps,
                                      replacements=("plain", "road") if k % trust.road_every == 0 else ("plain",),
                                      by="signed" if result.signed else "abs", n_random=trust.n_random,
                                      seed=trust.seed + fa.frame)
            tables.append(c.auc_table(model=ctx.name, method=method))
    expected = pd.concat(tables, ignore_index=True)
    got = found.tables["faithfulness_auc.csv"]
    pd.testing.assert_frame_equal(got, expected, rtol=0, atol=1e-6)


# -- the randomisation cascade ----------------------------------------------------------------------------

@pytest.mark.parametrize("sanity_steps", [4, 3])  # 4: the run's IG maps serve as the trained ones
def test_the_cascade_of_several_methods_runs_one_context_per_model(sanity_steps, tiny_checkpoints, kitti_mini,
                                                                   monkeypatch):
    import avo_xai.inference.recurrent as recurrent
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.models.vonet.checkpoint import load_checkpoint
    from avo_xai.trust.base import TrustContext, TrustSettings
    from avo_xai.trust.sanity import SanityCheck, cascade_stages, cascading_randomisation

    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    model = ckpt.build_model().eval()
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(0, 7), tuple(ckpt.input_size),
                            progress=False)
    frames = range(3, 7)
    settings = AttributionSettings(steps=4)
    trust = TrustSettings(methods=("ig", "saliency"), sanity_frames=2, sanity_steps=sanity_steps)
    context = recurrent.run_context(model, stack)
    attributions = {m: SequenceExplainer(model, ckpt, settings, name="avo", method=m)
                    .explain(stack, frames, context=context, progress=False) for m in trust.methods}
    ctx = TrustContext(name="avo", model=model, card=ckpt, stack=stack, frames=frames, settings=settings, trust=trust,
                       context=context, attributions=attributions)

    passes = []
    real = recurrent.run_context
    monkeypatch.setattr(recurrent, "run_context", lambda m, s, *a, **k: passes.append(m) or real(m, s, *a, **k))
    found = SanityCheck().run(ctx)
    monkeypatch.undo()
    stages = cascade_stages(model)
    assert len(passes) == len(stages)  # one per randomised copy; the trained model's is the run's

    # each method's cascade alone, as the check ran it before: its own copies and context passes
    quiet = AttributionSettings(steps=sanity_steps, warn_above=float("inf"))
    chosen = ctx.spaced(trust.sanity_frames)
    for method in trust.methods:
        def explain(m, method=method):
            e = SequenceExplainer(m, ckpt, quiet, name="avo", method=method)
            return e.explain(stack, chosen, progress=False).saliency_stack()

        alone = cascading_randomisation(model, explain, seed=trust.seed, keep_maps=False)
        got = found.tables["sanity.csv"]
        got = got[got["method"] == method].drop(columns=["model", "method"]).reset_index(drop=True)
        pd.testing.assert_frame_equal(got, alone.table, rtol=0, atol=0)
