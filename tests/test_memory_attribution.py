"""Memory attribution: the recurrent state as an input of IG, with completeness over pair and
state together, the shares of models that ignore one or the other, and the result and plot."""

from __future__ import annotations


import matplotlib
import numpy as np
import pandas as pd
import pytest
import torch

matplotlib.use("Agg")

from avo_xai.attribution.baselines import PairBaseline  # noqa: E402
from avo_xai.attribution.memory import MemoryAttribution, MemoryResult  # noqa: E402
from avo_xai.attribution.targets import TranslationNorm  # noqa: E402
from avo_xai.data.kitti import KittiOdometry  # noqa: E402
from avo_xai.errors import AvoXaiError, ResultError  # noqa: E402
from avo_xai.inference.frames import FrameStack  # noqa: E402
from avo_xai.inference.recurrent import run_context  # noqa: E402
from avo_xai.models.vonet.checkpoint import load_checkpoint  # noqa: E402
from avo_xai.models.protocol import ContextSpec, ModelCard, as_vo_model  # noqa: E402
from avo_xai.viz.memory_plot import memory_timeline  # noqa: E402

SIZE = (32, 104)
HIDDEN = 8


class Toy(torch.nn.Module):
    """A small recurrent VO model of the protocol (not a VONet): a strided convolution of the pair
    (or of the frame difference, ``motion``), a bias-free tanh cell over a state (h, c) and a
    bias-free head. ``use_pair`` / ``use_state`` cut the images or the state out of the output;
    ``start`` fills the initial state; ``relative``: the output is a running sum and ``to_xi``
    takes the step before (``reference``) off it, as window models do."""

    input_size = SIZE

    def __init__(self, use_pair: bool = True, use_state: bool = True, motion: bool = False, start: float = 0.0,
                 context: ContextSpec | str = ContextSpec("sequence"), relative: bool = False, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.use_pair, self.use_state, self.motion = use_pair, use_state, motion
        self.start, self.relative = start, relative
        self.context = context
        self.conv = torch.nn.Conv2d(3 if motion else 6, 4, 5, stride=4, bias=False)
        self.inp = torch.nn.Linear(4, HIDDEN, bias=False)
        self.rec = torch.nn.Linear(HIDDEN, HIDDEN, bias=False)
        self.head = torch.nn.Linear(HIDDEN, 6, bias=False)
        with torch.no_grad():
            self.inp.weight.mul_(3.0)
            self.head.weight.mul_(2.0)

    def preprocess(self, images):
        return 2.0 * images - 1.0

    def initial_state(self, batch, like):
        h = torch.full((batch, HIDDEN), self.start, dtype=like.dtype, device=like.device)
        return (h, h.clone()) if self.context != "none" else None

    def step(self, pair, state):
        x = pair[:, 3:] - pair[:, :3] if self.motion else pair
        feat = torch.tanh(self.conv(x)).mean(dim=(2, 3))
        h, c = (state[0], state[1]) if state is not None else (pair.new_zeros(len(pair), HIDDEN),) * 2
        pre = 0.0
        if self.use_pair:
            pre = pre + self.inp(feat)
        if self.use_state:
            pre = pre + self.rec(h) + 0.5 * c
        h_new = torch.tanh(pre + (0.0 if self.use_pair else 0.3))
        c_new = 0.5 * c + 0.5 * h_new
        xi = self.head(h_new)
        if self.relative:  # native: (xi, running sum); to_xi takes the step before off the sum
            s = state[2] if state is not None and len(state) > 2 else torch.zeros_like(xi)
            return torch.cat([xi, s + xi], dim=1), (h_new, c_new, s + xi)
        return xi, (None if self.context == "none" else (h_new, c_new))

    def to_xi(self, native, reference=None):
        if not self.relative:
            return native
        return native[:, 6:] - (0.0 if reference is None else reference[:, 6:])


class RelativeToy(Toy):
    def initial_state(self, batch, like):
        h = torch.full((batch, HIDDEN), self.start, dtype=like.dtype, device=like.device)
        return h, h.clone(), torch.zeros(batch, 6, dtype=like.dtype, device=like.device)


def _card(model) -> ModelCard:
    return ModelCard(kind="python", arch="toy", path=None, sha256="0" * 64, input_size=model.input_size)


def _explainer(module, **kw) -> tuple:
    model = as_vo_model(module, "toy")
    return model, MemoryAttribution(model, _card(model), name="toy", **kw)


@pytest.fixture(scope="module")
def seq06(kitti_mini):
    return KittiOdometry(kitti_mini).sequence("06")


@pytest.fixture(scope="module")
def stack(seq06):
    return FrameStack.load(seq06, range(8), SIZE, progress=False)


def _direct_value(model, prev, cur, state, reference=None) -> float:
    """F straight through the model (not through the explainer's own forward)."""
    with torch.no_grad():
        pair = torch.cat([model.preprocess(prev), model.preprocess(cur)], dim=1)
        native, _ = model.step(pair, state)
        return float(TranslationNorm()(model.to_xi(native, reference))[0])


@pytest.mark.filterwarnings("ignore:avo. memory attribution completeness")
def test_completeness_over_pair_and_state_on_a_tiny_vonet(tiny_checkpoints, stack):
    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    net = ckpt.build_model()
    ctx = run_context(net, stack)
    frames = range(3, 5)
    coarse = MemoryAttribution(net, ckpt, steps=16).explain(stack, frames, context=ctx, progress=False)
    fine = MemoryAttribution(net, ckpt, steps=256).explain(stack, frames, context=ctx, progress=False)
    zeros = net.zero_state(1, torch.zeros(1))
    black = torch.zeros(1, 3, *SIZE)
    for f in fine.frames:
        # the tiny encoder's kinks make the path integral converge slowly: 1e-3 takes ~1000 steps
        assert f.completeness < 5e-3
        assert f.pair_share + f.memory_share == pytest.approx(1.0, abs=5e-3)
        # F(x, s) is the model's own output on the real state; F(b, s_b) its output on black and zeros
        assert f.f_input == pytest.approx(float(TranslationNorm()(ctx.xi_at(f.frame)[None])[0]), rel=1e-5)
        assert f.f_baseline == pytest.approx(_direct_value(net, black, black, zeros), rel=1e-5)
        assert abs(f.memory_sum) > 0.05 * abs(f.gap)  # the LSTM state carries part of the output
        assert len(f.memory_parts) == 2 and f.prev_map.shape == f.cur_map.shape == (3, *SIZE)
    assert np.median([f.completeness for f in fine.frames]) < np.median([f.completeness for f in coarse.frames]) / 3


def test_the_memory_part_of_a_vonet_alone_is_exact_and_start_is_zero(tiny_checkpoints, stack):
    """With the frames as their own baseline only the state moves along the path: the LSTM is
    smooth, so a few steps give F(x, s) - F(x, s_b) exactly; AVO's initial state is zeros."""
    ckpt = load_checkpoint(tiny_checkpoints["deepvo"])
    net = ckpt.build_model()

    def themselves(stack, t):
        images = stack.images(t - 1, t + 1)
        return images[0:1], images[1:2]

    res = {sb: MemoryAttribution(net, ckpt, steps=16, baseline=PairBaseline(themselves, "themselves"), state_baseline=sb).explain(
        stack, range(4, 6), progress=False) for sb in ("zero", "start")}
    for f in res["zero"].frames:
        assert np.abs(f.prev_map).sum() == 0.0 and np.abs(f.cur_map).sum() == 0.0
        assert f.f_baseline == f.f_memoryless and abs(f.gap) > 1e-4
        assert f.completeness < 1e-4 and f.memory_share == pytest.approx(1.0, abs=1e-4)
    assert res["zero"].table().drop(columns="model").equals(res["start"].table().drop(columns="model"))


def test_completeness_on_a_protocol_model_that_is_not_a_vonet(stack):
    model, mem = _explainer(Toy(start=0.2), steps=64)
    res = mem.explain(stack, range(2, 6), progress=False)
    ctx = run_context(model, stack)
    for f in res.frames:
        assert f.completeness < 1e-3
        assert f.pair_sum + f.memory_sum == pytest.approx(f.gap, rel=1e-3)
        assert f.f_input == pytest.approx(float(TranslationNorm()(ctx.xi_at(f.frame)[None])[0]), rel=1e-5)
        assert 0.0 < abs(f.memory_share) and 0.0 < abs(f.pair_share)


def test_completeness_with_a_reference_counts_the_reference_as_memory(stack):
    model, mem = _explainer(RelativeToy(relative=True, context=ContextSpec("window", 3)), steps=64)
    res = mem.explain(stack, range(2, 6), progress=False)
    for f in res.frames:  # from frame 2 on, frame t's window holds a step before it
        assert len(f.memory_parts) == 4  # h, c, the running sum, the reference
        assert f.completeness < 1e-3
        assert abs(f.memory_parts[3]) > 0


def test_a_model_that_ignores_its_state_has_no_memory_share(stack):
    _, mem = _explainer(Toy(use_state=False), steps=16)
    for f in mem.explain(stack, range(2, 6), progress=False).frames:
        assert f.memory_sum == 0.0 and all(p == 0.0 for p in f.memory_parts)
        assert f.memory_share == 0.0 and f.pair_share == pytest.approx(1.0, abs=1e-3)
        assert f.f_memoryless == pytest.approx(f.f_input, rel=1e-6)


def test_a_model_that_reads_only_its_state_has_all_its_share_in_memory(stack):
    _, mem = _explainer(Toy(use_pair=False, start=0.4), steps=32)
    for f in mem.explain(stack, range(2, 6), progress=False).frames:
        assert np.abs(f.prev_map).sum() == 0.0 and np.abs(f.cur_map).sum() == 0.0
        assert f.memory_share == pytest.approx(1.0, abs=1e-3)
        assert f.f_input != pytest.approx(f.f_baseline, abs=1e-6)


def test_the_same_frame_twice_moves_the_model_and_memory_explains_it(seq06, stack):
    """The issue's case: no motion visible in the pair, yet a motion out, all of it from the state."""
    still = FrameStack(sequence=seq06, frames=stack.frames, size=stack.size, data=stack.data.copy())
    t = 6
    still.data[t] = still.data[t - 1]
    model, mem = _explainer(Toy(motion=True), steps=32)
    f = mem.explain(still, range(t, t + 1), progress=False).frames[0]
    assert f.f_input > 1e-3  # motion out although the pair shows none
    assert f.f_memoryless < 1e-9  # without memory the still pair gives no motion
    assert f.memory_share == pytest.approx(1.0, abs=1e-3) and abs(f.pair_share) < 1e-3
    # prev and cur attributions cancel: only their difference enters the model
    assert np.allclose(f.prev_map, -f.cur_map, atol=1e-6 * np.abs(f.cur_map).max())
    moving = mem.explain(stack, range(t, t + 1), progress=False).frames[0]
    assert moving.f_memoryless > 1e-3 and abs(moving.pair_share) > 0.01


def test_a_model_without_state_has_memory_share_zero(stack):
    model, mem = _explainer(Toy(use_state=False, context="none"), steps=16)
    assert model.context.kind == "none"
    res = mem.explain(stack, range(1, 4), progress=False)
    for f in res.frames:
        assert f.memory_parts == () and f.memory_sum == 0.0 and f.memory_share == 0.0
        assert f.f_memoryless == f.f_input and f.completeness < 1e-3


def test_start_and_zero_state_baselines_differ_as_they_should(stack):
    start_value = 0.5
    model, by_start = _explainer(Toy(start=start_value), steps=32, state_baseline="start")
    _, by_zero = _explainer(Toy(start=start_value), steps=32, state_baseline="zero")
    ctx = run_context(model, stack)
    a, b = (m.explain(stack, range(1, 4), context=ctx, progress=False) for m in (by_start, by_zero))
    first_start, first_zero = a.frame(1), b.frame(1)
    # before frame 1 the state is the initial one: against 'start' memory contributes nothing
    assert first_start.memory_sum == 0.0 and first_start.f_memoryless == pytest.approx(first_start.f_input)
    assert abs(first_zero.memory_sum) > 1e-4 and first_zero.f_memoryless != pytest.approx(first_zero.f_input)
    black = torch.zeros(1, 3, *SIZE)
    initial = model.initial_state(1, black)
    zeros = tuple(torch.zeros_like(x) for x in initial)
    for fs, fz in zip(a.frames, b.frames):
        assert fs.f_input == fz.f_input  # the same point explained
        assert fs.f_baseline == pytest.approx(_direct_value(model, black, black, initial), rel=1e-5)
        assert fz.f_baseline == pytest.approx(_direct_value(model, black, black, zeros), rel=1e-5)
        assert fs.f_baseline != pytest.approx(fz.f_baseline, rel=1e-3)
        assert fs.completeness < 1e-3 and fz.completeness < 1e-3
    assert a.state_baseline == "start" and b.state_baseline == "zero"


def test_image_baselines_come_from_a_callable_with_its_seed_and_name(stack):
    """The memory attribution takes the engine's baselines: a per-image callable gets the seeds
    the engine gives it (two a frame), and a named one names the result."""
    calls = []

    def grey(image, seed):
        calls.append(seed)
        return torch.full_like(image, 0.5)

    model, mem = _explainer(Toy(), steps=16, baseline=grey, seed=7)
    res = mem.explain(stack, range(2, 4), progress=False)
    assert calls == [7 * 1000003 + 4, 7 * 1000003 + 5, 7 * 1000003 + 6, 7 * 1000003 + 7] and res.baseline == "custom"
    ctx = run_context(model, stack)
    grey_img = torch.full((1, 3, *SIZE), 0.5)
    zeros = tuple(torch.zeros_like(x) for x in ctx.state_before(2))
    assert res.frame(2).f_baseline == pytest.approx(_direct_value(model, grey_img, grey_img, zeros), rel=1e-5)
    black = MemoryAttribution(model, _card(model), steps=16).explain(stack, range(2, 3), progress=False)
    assert black.baseline == "black" and black.frame(2).f_baseline != pytest.approx(res.frame(2).f_baseline)
    grey.name = "grey"
    assert MemoryAttribution(model, _card(model), baseline=grey).baseline_label == "grey"


def test_user_errors_are_avoxai_errors(stack):
    model = as_vo_model(Toy(), "toy")
    with pytest.raises(AvoXaiError, match="state baseline"):
        MemoryAttribution(model, _card(model), state_baseline="mean")
    with pytest.raises(AvoXaiError, match="unknown baseline"):
        MemoryAttribution(model, _card(model), baseline="grey").explain(stack, range(1, 2), progress=False)
    mem = MemoryAttribution(model, _card(model), steps=4)
    with pytest.raises(AvoXaiError, match="frame 0"):
        mem.explain(stack, range(0, 2), progress=False)
    small = MemoryAttribution(model, _card(model), steps=4,
                              baseline=PairBaseline(lambda s, t: (torch.zeros(1, 3, 8, 8),) * 2))
    with pytest.raises(AvoXaiError, match="shape"):
        small.explain(stack, range(1, 2), progress=False)
    with pytest.raises(AvoXaiError, match="initial_state"):
        class Odd(Toy):
            def initial_state(self, batch, like):
                return torch.zeros(batch, 3), torch.zeros(batch, 3)

        odd = as_vo_model(Odd(), "odd")
        MemoryAttribution(odd, _card(odd), steps=4, state_baseline="start").explain(
            stack, range(2, 3), context=run_context(model, stack), progress=False)


def test_result_table_save_load_and_timeline(tmp_path, stack):
    _, mem = _explainer(Toy(start=0.2), steps=16)
    res = mem.explain(stack, range(2, 5), progress=False)
    table = res.table()
    assert list(table.columns) == ["model", "frame", "f_input", "f_baseline", "f_memoryless", "f_pairless",
                                   "pair_sum", "memory_sum", "pair_share", "memory_share", "pair_effect_share",
                                   "memory_effect_share", "completeness"]
    assert table["frame"].tolist() == [2, 3, 4]
    gap = table["f_input"] - table["f_baseline"]
    assert np.allclose(table["pair_share"], table["pair_sum"] / gap)
    assert np.allclose(table["memory_share"], table["memory_sum"] / gap)
    # by intervention: the pair alone replaced (state held), the state alone replaced (pair held)
    assert np.allclose(table["pair_effect_share"], (table["f_input"] - table["f_pairless"]) / gap)
    assert np.allclose(table["memory_effect_share"], (table["f_input"] - table["f_memoryless"]) / gap)
    back = MemoryResult.load(res.save(tmp_path / "mem"))
    assert back.table().equals(table) and back.meta() == res.meta()
    assert back.frames[0].memory_parts == res.frames[0].memory_parts and back.frames[0].prev_map is None
    assert "memory share" in res._repr_html_() and "<table" in res._repr_html_()
    (tmp_path / "empty").mkdir()
    with pytest.raises(ResultError):
        MemoryResult.load(tmp_path / "empty")
    two = table.assign(model="other")
    fig = memory_timeline(pd.concat([table, two]), unit="m", title="memory")
    assert len(fig.axes) == 3 and len(fig.axes[0].lines) == 4  # 2 reference lines, pair, memory
    assert np.allclose(fig.axes[0].lines[3].get_ydata(), table["memory_share"])
    assert len(memory_timeline(table, outputs=False).axes) == 1
    with pytest.raises(AvoXaiError, match="columns"):
        memory_timeline(table.drop(columns=["memory_share"]))


def test_the_loss_target_needs_and_uses_ground_truth(seq06, stack):
    model = as_vo_model(Toy(start=0.2), "toy")
    card = ModelCard(kind="python", arch="toy", path=None, sha256=None, input_size=SIZE,
                     target_cov=np.diag([0.05, 0.02, 0.4, 0.004, 0.02, 0.004]) ** 2)
    mem = MemoryAttribution(model, card, target="loss", steps=32)
    with pytest.raises(AvoXaiError, match="ground truth"):
        mem.explain(stack, range(2, 4), progress=False)
    rel = seq06.relative_poses()
    T_star = {t: torch.as_tensor(rel[t - 1], dtype=torch.float32)[None] for t in range(2, 4)}
    res = mem.explain(stack, range(2, 4), T_star=T_star, progress=False)
    assert res.target == "loss" and res.checkpoint_sha256 == ""
    for f in res.frames:
        assert f.f_input > 0 and f.completeness < 1e-3


class ScalarState(Toy):
    """A state of one tensor with one number per example: the state may be any batch-first tensor."""

    def initial_state(self, batch, like):
        return torch.full((batch,), 0.3, dtype=like.dtype, device=like.device)

    def step(self, pair, state):
        feat = torch.tanh(self.conv(pair)).mean(dim=(1, 2, 3))
        new = torch.tanh(feat + 0.8 * state)
        return torch.stack([0 * new, 0 * new, new, 0 * new, 0 * new, 0 * new], dim=1), new


def test_a_single_tensor_state_of_one_number_per_example(stack):
    _, mem = _explainer(ScalarState(), steps=32, state_baseline="start")
    res = mem.explain(stack, range(1, 4), progress=False)
    # the state, then the reference (the step before), which this model's to_xi ignores
    assert len(res.frame(2).memory_parts) == 2 and res.frame(2).memory_parts[1] == 0.0
    assert res.frame(1).memory_sum == 0.0
    assert abs(res.frame(3).memory_sum) > 0 and all(f.completeness < 1e-3 for f in res.frames)
