"""The integrated-gradients engine: completeness, recurrent context, state layout, colour scale,
cache, and the saliency command end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from captum.attr import IntegratedGradients

from avo_xai.attribution.baselines import make_baseline
from avo_xai.attribution.cache import AttributionCache
from avo_xai.inference.recurrent import run_context as compute_context
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.attribution.result import AttributionResult, FrameAttribution
from avo_xai.attribution.targets import make_target
from avo_xai.data.kitti import KittiOdometry
from avo_xai.errors import AvoXaiError
from avo_xai.inference.frames import FrameStack
from avo_xai.models.vonet.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def mini_stack(kitti_mini):
    seq = KittiOdometry(kitti_mini).sequence("06")
    return FrameStack.load(seq, range(12), (32, 104), progress=False)


def _engine(path, **kw) -> SequenceExplainer:
    ckpt = load_checkpoint(path)
    return SequenceExplainer(ckpt.build_model(), ckpt, AttributionSettings(**kw), name=ckpt.arch)


def test_completeness_shrinks_with_steps_and_is_small_at_enough_steps(tiny_checkpoints, mini_stack):
    engine = _engine(tiny_checkpoints["deepvo"], target="tz", baseline="black")
    ctx = compute_context(engine.model, mini_stack)

    def completeness(steps):
        out = []
        for t in (2, 4, 6, 8):
            images = mini_stack.images(t - 1, t + 1)
            fa = engine.attribute_frame(images[0:1], images[1:2], ctx.state_before(t), t, steps=steps)
            # completeness is what it says: sum of attributions against F(x) - F(baseline)
            total = float(fa.prev.sum(dtype=np.float64) + fa.cur.sum(dtype=np.float64))
            assert abs(total - (fa.f_input - fa.f_baseline)) == pytest.approx(abs(fa.delta), rel=1e-2, abs=1e-6)
            out.append(fa.completeness)
        return np.median(out)

    coarse, fine = completeness(8), completeness(512)
    assert fine < 0.01 and fine < coarse / 5


def test_tolerance_raises_steps_until_met(tiny_checkpoints, mini_stack):
    engine = _engine(tiny_checkpoints["avo"], target="trans_norm", steps=4, tolerance=0.002, max_steps=512,
                     rule="nested")
    ctx = compute_context(engine.model, mini_stack)
    images = mini_stack.images(2, 4)
    fa = engine.attribute_frame(images[0:1], images[1:2], ctx.state_before(3), 3)
    # the nested rule's levels: 4, 12, 36, 108, 324 (the next, 972, passes --max-steps)
    assert fa.steps in (12, 36, 108, 324) and (fa.quadrature_error <= 0.002 or fa.steps == 324)
    assert fa.gradient_evaluations == fa.steps  # every level reused, nothing recomputed


def test_context_equals_running_the_prefix_by_hand(tiny_checkpoints, mini_stack):
    """The engine's F(x) and attribution for frame t equal a direct computation that runs
    frames 0..t-1 step by step and calls captum itself."""
    engine = _engine(tiny_checkpoints["deepvo"], target="ry", baseline="mean", steps=16)
    model = engine.model
    t = 7
    state = None
    with torch.no_grad():
        for k in range(1, t):
            _, state = model.step(mini_stack.model_pairs(model, k, k + 1), state)
        xi_t, _ = model.step(mini_stack.model_pairs(model, t, t + 1), state)
    result = engine.explain(mini_stack, range(t, t + 1), progress=False)
    fa = result.frames[0]
    assert fa.f_input == pytest.approx(float(xi_t[0, 4]), abs=1e-6)

    def f(p, c, h, cc):  # images in [0, 1], as the engine attributes them
        xi, _ = model.step(torch.cat([p - 0.5, c - 0.5], 1), (h, cc))
        return xi[:, 4]

    images = mini_stack.images(t - 1, t + 1)
    prev, cur = images[0:1], images[1:2]
    (a_prev, a_cur) = IntegratedGradients(f).attribute(
        (prev, cur), baselines=(make_baseline("mean", prev), make_baseline("mean", cur)),
        additional_forward_args=state, n_steps=16)
    assert np.allclose(fa.prev, a_prev[0].numpy(), atol=1e-6 * np.abs(fa.prev).max() + 1e-9, rtol=1e-4)
    assert np.allclose(fa.cur, a_cur[0].numpy(), atol=1e-6 * np.abs(fa.cur).max() + 1e-9, rtol=1e-4)


def test_state_reaches_the_lstm_batch_first_and_intact(tiny_checkpoints, mini_stack, monkeypatch):
    """Fails if captum's step expansion scrambles the recurrent state on its way to the LSTM."""
    engine = _engine(tiny_checkpoints["avo"], target="tz", steps=12, internal_batch=6)
    ctx = compute_context(engine.model, mini_stack)
    h_ref, c_ref = ctx.state_before(4)
    seen = []
    lstm_step = engine.step.lstm_step

    def spy(f, h, c):
        seen.append((h.detach().clone(), c.detach().clone()))
        return lstm_step(f, h, c)

    monkeypatch.setattr(engine.step, "lstm_step", spy)
    engine.explain(mini_stack, range(4, 5), context=ctx, progress=False)
    layers, hidden = engine.model.config.lstm_layers, engine.model.config.lstm_hidden
    assert len(seen) >= 2 and any(h.shape[0] == 6 for h, _ in seen)  # the 12 steps in batches of 6
    for h, c in seen:
        assert h.shape[1:] == (layers, hidden)
        for b in range(h.shape[0]):  # every expanded example carries the frame's own state
            assert torch.equal(h[b], h_ref[0]) and torch.equal(c[b], c_ref[0])
    # the nn.LSTM layout (layers, B, hidden) handed to captum is refused, not silently mixed up
    z = engine.step.stem_output(mini_stack.model_pairs(engine.model, 4, 5))
    with pytest.raises(AvoXaiError, match="batch-first"):
        engine._ig.attribute(z, additional_forward_args=(h_ref.transpose(0, 1), c_ref.transpose(0, 1), None),
                             n_steps=4)


def test_ig_steps_run_with_freed_memory_kept_and_the_heap_is_given_back(tiny_checkpoints, mini_stack,
                                                                          monkeypatch):
    """Every IG step runs inside retained_heap (no page faults on each step's activations); the
    block is re-entrant and ends with the allocator as it was."""
    from avo_xai.attribution import _heap

    engine = _engine(tiny_checkpoints["avo"], target="tz", steps=4)
    inside = []
    lstm_step = engine.step.lstm_step
    monkeypatch.setattr(engine.step, "lstm_step", lambda f, h, c: inside.append(_heap.active()) or lstm_step(f, h, c))
    engine.explain(mini_stack, range(2, 4), progress=False)
    assert inside and all(inside)
    assert not _heap.active()
    with _heap.retained_heap():
        with _heap.retained_heap():
            assert _heap.active()
        assert _heap.active()  # the inner block does not end the outer one
    assert not _heap.active()
    with pytest.raises(RuntimeError), _heap.retained_heap():
        raise RuntimeError("an error inside")
    assert not _heap.active()


def test_frozen_step_equals_the_model_step(tiny_checkpoints, mini_stack):
    """The attribution copy (BatchNorm folded, path after the first convolution, LSTM cells) is
    the same function as the model's own step, and its stem gradient pull-back is the transpose."""
    engine = _engine(tiny_checkpoints["avo"], target="tz", steps=4)
    ctx = compute_context(engine.model, mini_stack)
    pairs = mini_stack.model_pairs(engine.model, 3, 6)
    h, c = ctx.h[2:5], ctx.c[2:5]  # the states before frames 3, 4, 5
    with torch.no_grad():
        xi_model, _ = engine.model.step(pairs, (h, c))
        xi_frozen = engine.step.xi_from_stem(engine.step.stem_output(pairs), h, c)
    assert torch.allclose(xi_frozen, xi_model, rtol=1e-4, atol=1e-5 * float(xi_model.abs().max()))
    x = pairs[:1].clone().requires_grad_(True)
    g = torch.randn_like(engine.step.stem(x)).permute(0, 2, 3, 1)  # (N, H', W', C) as stem_output gives
    (g_auto,) = torch.autograd.grad((engine.step.stem(x).permute(0, 2, 3, 1) * g).sum(), x)
    assert torch.allclose(engine.step.stem_input_gradient(g, x.shape), g_auto, rtol=1e-4, atol=1e-5)


def test_targets_and_baselines():
    xi = torch.tensor([[0.1, -0.2, 0.9, 0.01, 0.02, -0.03]])
    assert float(make_target("tz")(xi)) == pytest.approx(0.9)
    assert float(make_target("trans_norm")(xi)) == pytest.approx(float(xi[0, :3].norm()))
    assert float(make_target("rot_norm")(xi)) == pytest.approx(float(xi[0, 3:].norm()))
    from avo_xai.geometry import se3_exp

    T = torch.as_tensor(se3_exp(xi.double()), dtype=torch.float32)
    assert float(make_target("loss", np.eye(6))(xi, T)) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(AvoXaiError, match="unknown target"):
        make_target("everything")
    frame = torch.rand(1, 3, 20, 30)  # baselines are images in [0, 1], like the inputs
    assert torch.all(make_baseline("black", frame) == 0.0)
    assert torch.allclose(make_baseline("mean", frame).mean((2, 3)), frame.mean((2, 3)))
    blurred = make_baseline("blur", frame)
    assert blurred.std() < frame.std() and blurred.shape == frame.shape
    n1, n2 = make_baseline("noise", frame, seed=3), make_baseline("noise", frame, seed=3)
    assert torch.equal(n1, n2) and n1.min() >= 0.0 and n1.max() <= 1.0


def test_one_colour_scale_across_frames_and_models():
    from avo_xai.analyses.saliency import SaliencyRun
    from avo_xai.viz.overlay import red_overlay, shared_clip

    def result(name, scale):
        frames = [FrameAttribution(t, np.full((3, 4, 5), scale * t, np.float32), np.zeros((3, 4, 5), np.float32),
                                   1.0, 0.0, 0.0, 8) for t in (1, 2, 3)]
        return AttributionResult(name, "avo", "", "07", "tz", "black", 8, (4, 5), frames)

    run = SaliencyRun(sequence=None, frames=range(1, 4), settings=AttributionSettings(),
                      results={"a": result("a", 1.0), "b": result("b", 10.0)}, checkpoints={})
    all_values = np.concatenate([r.saliency_stack().ravel() for r in run.results.values()])
    assert run.clip() == pytest.approx(np.percentile(all_values, 99.0))
    assert shared_clip([np.ones(3)]) == 1.0
    rgb = np.full((4, 5, 3), 128, np.uint8)
    clip = run.clip()
    same = np.full((4, 5), 3.0)
    assert np.array_equal(red_overlay(rgb, same, clip), red_overlay(rgb, same.copy(), clip))
    low, high = red_overlay(rgb, np.full((4, 5), 1.0), clip), red_overlay(rgb, np.full((4, 5), 30.0), clip)
    assert high[..., 0].mean() > low[..., 0].mean() and high[..., 1].mean() < low[..., 1].mean()


def test_cache_hit_does_not_recompute(tiny_checkpoints, mini_stack, tmp_path, monkeypatch):
    cache = AttributionCache(tmp_path)
    engine = _engine(tiny_checkpoints["avo"], steps=8)
    first = engine.explain(mini_stack, range(2, 5), cache=cache, progress=False)
    assert cache.misses == 3 and cache.hits == 0

    def boom(*a, **k):
        raise AssertionError("recomputed despite the cache")

    monkeypatch.setattr(engine, "attribute_frame", boom)
    again = engine.explain(mini_stack, range(2, 5), cache=cache, progress=False)
    assert cache.hits == 3
    for a, b in zip(first.frames, again.frames):
        assert np.allclose(a.prev, b.prev, rtol=2e-3, atol=2e-3 * np.abs(a.prev).max())
        assert a.f_input == b.f_input
    other = _engine(tiny_checkpoints["avo"], steps=9)  # other steps: another key
    monkeypatch.setattr(other, "attribute_frame", boom)
    with pytest.raises(AssertionError, match="recomputed"):
        other.explain(mini_stack, range(2, 3), cache=cache, progress=False)


def test_result_save_load_round_trip(tiny_checkpoints, mini_stack, tmp_path):
    res = _engine(tiny_checkpoints["deepvo"], steps=8).explain(mini_stack, range(1, 3), progress=False)
    res.save(tmp_path / "r")
    back = AttributionResult.load(tmp_path / "r")
    assert back.model == res.model and [f.frame for f in back.frames] == [1, 2]
    assert np.allclose(back.frames[1].cur, res.frames[1].cur, rtol=1e-3, atol=1e-3 * np.abs(res.frames[1].cur).max())
    assert "AttributionResult" in back._repr_html_()


def _run_cli(args):
    from avo_xai.cli.main import main

    return main(args)


def test_saliency_cli_on_kitti_mini(tiny_checkpoints, kitti_mini, tmp_path, capsys):
    out = tmp_path / "sal"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = _run_cli(["saliency", "--seq", "06", "--frames", "10:13", "--kitti-root", str(kitti_mini),
                   "--models", models, "--steps", "8", "--no-cache", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == "saliency" and manifest["parameters"]["baseline"] == "black"
    assert manifest["machine"]["cores"] >= 1 and manifest["machine"]["cpu"]
    assert set(manifest["checkpoints"]) == {"avo:avo-tiny", "deepvo:deepvo-tiny"}
    assert all(len(c["sha256"]) == 64 for c in manifest["checkpoints"].values())
    assert manifest["data"]["native_size"] == [370, 1226]
    import cv2

    panel = cv2.imread(str(out / "panels" / "000011.png"))
    assert panel.shape[1] > 3 * 1226  # frame | avo | deepvo at native resolution
    assert (out / "saliency.gif").stat().st_size > 0
    html = (out / "report.html").read_text()
    assert "data:image/png;base64" in html and "black baseline" in html and "Completeness" in html
    back = AttributionResult.load(out / "avo:avo-tiny")
    assert [f.frame for f in back.frames] == [10, 11, 12]


@pytest.mark.parametrize("args, message", [
    (["--frames", "40:60"], "out of range"),
    (["--seq", "13"], "sequence 13"),
    (["--models", "pyproject.toml"], "not a readable torch checkpoint"),
])
def test_saliency_bad_input_one_line_no_output(tiny_checkpoints, kitti_mini, tmp_path, capsys, args, message):
    out = tmp_path / "never"
    base = {"--seq": "06", "--frames": "1:3", "--models": str(tiny_checkpoints["avo"])}
    for k in range(0, len(args), 2):
        base[args[k]] = args[k + 1]
    argv = ["saliency", "--kitti-root", str(kitti_mini), "--steps", "4", "--no-cache", "--out", str(out)]
    for k, v in base.items():
        argv += [k, v]
    rc = _run_cli(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_loss_target_without_ground_truth_is_refused(tiny_checkpoints, kitti_mini, tmp_path, capsys):
    import shutil

    root = tmp_path / "kitti"
    shutil.copytree(kitti_mini / "sequences", root / "sequences")  # no poses/
    rc = _run_cli(["saliency", "--kitti-root", str(root), "--seq", "06", "--frames", "1:3", "--models",
                   str(tiny_checkpoints["avo"]), "--target", "loss", "--out", str(tmp_path / "o")])
    assert rc == 1 and "ground truth" in capsys.readouterr().err


def test_completeness_warning_names_a_near_zero_output_gap():
    from avo_xai.attribution.engine import completeness_warning
    from avo_xai.attribution.result import FrameAttribution

    def frame(t, fx, fb, delta):
        z = np.zeros((3, 2, 2), np.float32)
        return FrameAttribution(frame=t, prev=z, cur=z, f_input=fx, f_baseline=fb, delta=delta, steps=50)

    good = [frame(t, 1.0, 0.7, 0.001) for t in range(5)]
    assert completeness_warning("m", good, 0.05) is None
    converged_badly = completeness_warning("m", good + [frame(9, 1.0, 0.7, 0.06)], 0.05)
    assert "1 of 6 frames" in converged_badly and "frame 9" in converged_badly
    assert "ill-conditioned" not in converged_badly and "raise --steps" in converged_badly
    flat = completeness_warning("m", good + [frame(7, 0.826, 0.823, 0.002)], 0.05)
    assert "frame 7" in flat and "ill-conditioned" in flat and "0.003" in flat
    with_tolerance = completeness_warning("m", good + [frame(9, 1.0, 0.7, 0.06)], 0.05, tolerance=0.01)
    assert "lower --tolerance (now 0.01) or raise --max-steps" in with_tolerance
    assert "pass --tolerance" not in with_tolerance
