"""Settings and messages that say what they are (issue 34): ``--max-steps`` judged only where it
applies, ``--tolerance`` called the estimate it is with a safety factor that makes it a bound
where measured, ``trust --checks lags`` without ``--lags``, the lag profile's older state from the
memory check's baseline, no OpenCV log line beside our own, and a cache warning that says what
it skips."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import TOLERANCE_SAFETY_BOUND, AttributionSettings, SequenceExplainer
from avo_xai.attribution.memory import MemoryAttribution
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.errors import AvoXaiError, ResultError
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.protocol import ModelCard, as_vo_model
from avo_xai.trust.base import TrustContext, TrustSettings
from avo_xai.trust.lags import STATE_LAG, attribute_lags

from helpers import one_error_line


def _run(*args) -> int:
    return main([str(a) for a in args])


def _stack(kitti_mini, size, n: int = 8) -> FrameStack:
    return FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(n), size, progress=False)


# ----------------------------------------------------------------------------- --max-steps


def test_max_steps_below_the_default_steps_is_fine_with_a_tolerance():
    """``--tolerance T --max-steps 36`` failed with "--max-steps 36 is below --steps 50", a --steps
    nobody gave and that the rules of a tolerance (fitted, nested) do not use."""
    s = AttributionSettings(tolerance=0.01, max_steps=36)
    assert s.resolved_rule == "fitted" and s.max_steps == 36
    AttributionSettings(tolerance=0.01, max_steps=36, rule="nested")
    AttributionSettings(steps=500)  # without a tolerance max_steps is not used at all
    with pytest.raises(AvoXaiError, match="max_steps 36 is below steps 50, where the Gauss-Legendre"):
        AttributionSettings(tolerance=0.01, max_steps=36, rule="gausslegendre")  # there it is the start


def test_the_cli_takes_tolerance_with_a_small_max_steps(kitti_mini, tiny_checkpoints, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    rc = _run("saliency", "--seq", "06", "--frames", "3:4", "--kitti-root", kitti_mini, "--models",
              tiny_checkpoints["avo"], "--tolerance", "0.5", "--max-steps", "36", "--out", tmp_path / "out")
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "is below --steps" not in err and "the model's fitted placement" in out and "an estimate, not a bound" in out
    assert "(--tolerance; an estimate, not a bound)" in (tmp_path / "out" / "report.html").read_text()


@pytest.mark.parametrize("args, words", [
    (["--steps", "50", "--max-steps", "10"], "--max-steps 10 is below --steps 50, and without --tolerance"),
    (["--tolerance-safety", "3"], "--tolerance-safety 3 multiplies the error estimate of --tolerance"),
    (["--tolerance", "0.01", "--tolerance-safety", "0.5"], "--tolerance-safety"),
])
def test_settings_that_do_not_apply_are_one_line(args, words, kitti_mini, tiny_checkpoints, tmp_path, capsys):
    rc = _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
              tiny_checkpoints["avo"], *args, "--out", tmp_path / "out")
    err = capsys.readouterr().err
    assert rc in (1, 2) and words in err, err
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- --tolerance


def test_the_settings_and_the_help_call_the_tolerance_an_estimate(capsys):
    from avo_xai.cli import _options

    doc = " ".join(AttributionSettings.__doc__.split())
    assert "an *estimate*" in doc and "An estimate is not a bound" in doc
    # the nested rule does not double the steps or wait for completeness; Gauss-Legendre does
    assert "The fitted placement (the default with a tolerance" in doc
    assert "The nested rule goes up its levels of 4, 12, 36" in doc
    assert "Gauss-Legendre starts at ``steps`` and doubles them until both the completeness error" in doc
    assert _options.TOLERANCE_SAFETY_BOUND == TOLERANCE_SAFETY_BOUND  # the help's copy, without torch
    assert _run("saliency", "--help") == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "ESTIMATED relative error" in text and "An estimate, not a bound" in text
    assert "--tolerance-safety F" in text and f"{TOLERANCE_SAFETY_BOUND:g} kept the true error" in text


def _comp(q, completeness=0.001):
    return pd.DataFrame({"quadrature_error": q, "completeness": [completeness] * len(q),
                         "gradient_evaluations": [36] * len(q)})


def test_the_summary_names_the_rule_that_ran():
    from avo_xai.cli.saliency_cmd import tolerance_sentence

    nested = tolerance_sentence(_comp([0.004, 0.008]), AttributionSettings(tolerance=0.01, rule="nested"))
    assert "nested midpoint rule" in nested and "estimate" in nested and "Gauss-Legendre" not in nested
    fitted = tolerance_sentence(_comp([0.004, 0.008]), AttributionSettings(tolerance=0.01))  # the default
    assert "the model's fitted placement" in fitted and "Gauss-Legendre" not in fitted and "completeness" not in fitted
    gl = tolerance_sentence(_comp([0.004, 0.008]), AttributionSettings(tolerance=0.01, rule="gausslegendre"))
    assert "Gauss-Legendre" in gl and "nested" not in gl and "completeness too" in gl
    # the factor is part of the comparison the sentence reports
    safe = tolerance_sentence(_comp([0.003, 0.008]), AttributionSettings(tolerance=0.01, tolerance_safety=3))
    assert safe.startswith("warning: --tolerance 0.01 was NOT reached on 1 of 2 frames") and "3x that compared" in safe


class OneLayerRelu(torch.nn.Module):
    """tz = v . relu(W pair + c): a ReLU network whose IG has a closed form (each unit is on for
    the part of the straight path where its affine input is positive)."""

    input_size = (8, 24)
    context = "none"

    def __init__(self, seed: int, units: int = 24) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        n = 6 * 8 * 24
        self.w = torch.nn.Parameter(torch.randn(units, n, generator=g, dtype=torch.float64) * (2.0 / n) ** 0.5)
        self.c = torch.nn.Parameter(torch.randn(units, generator=g, dtype=torch.float64) * 0.5)
        self.v = torch.nn.Parameter(torch.randn(units, generator=g, dtype=torch.float64))

    def step(self, pair, state):
        x = pair.flatten(1).to(self.w.dtype)
        tz = (torch.relu(x @ self.w.T + self.c) @ self.v).to(pair.dtype)
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), None

    def exact_ig(self, x: torch.Tensor, b: torch.Tensor) -> np.ndarray:
        """IG from b to x (network input, (6, H, W)) in float64, exactly."""
        with torch.no_grad():
            x, b = x.double().flatten(), b.double().flatten()
            c0, c1 = self.w @ b + self.c, self.w @ x + self.c
            cross = c0 / (c0 - c1)  # where the unit switches, if it does
            on = torch.where((c0 > 0) & (c1 > 0), 1.0, torch.where((c0 <= 0) & (c1 <= 0), 0.0,
                                                                   torch.where(c0 > 0, cross, 1.0 - cross)))
            return ((x - b) * ((self.v * on) @ self.w)).view(6, 8, 24).numpy()


#: a network of that family whose estimate at --tolerance 0.02 holds while its true error does not
SEED_ESTIMATE_MISSES = 11


def _relu_case(kitti_mini, seed: int):
    """(run(**settings) -> (FrameAttribution, true relative error)) of one network and pair."""
    net = OneLayerRelu(seed)
    model = as_vo_model(net, "relu")
    card = ModelCard(kind="test", arch="relu", path=None, sha256=None, input_size=net.input_size)
    images = _stack(kitti_mini, net.input_size, 6).images(2, 4)
    prev, cur = images[0:1], images[1:2]
    exact = net.exact_ig(torch.cat([prev, cur], 1)[0] - 0.5, torch.full((6, 8, 24), -0.5))  # black baseline

    def run(**settings):
        s = AttributionSettings(target="tz", baseline="black", internal_batch=128, **{"rule": "nested", **settings})
        fa = SequenceExplainer(model, card, s, name="relu").attribute_frame(prev, cur, None, 3)
        got = np.concatenate([fa.prev, fa.cur]).astype(np.float64)
        return fa, float(np.linalg.norm(got - exact) / np.linalg.norm(exact))

    return run


def test_the_estimate_is_not_a_bound_and_the_safety_factor_makes_it_one(kitti_mini):
    """A one-layer ReLU network with the closed-form IG: at --tolerance 0.02 the nested rule stops
    where its estimate is within it and the true error is not; with the factor the help states the
    steps rise and the true error is within the tolerance, at every tolerance tried."""
    run = _relu_case(kitti_mini, SEED_ESTIMATE_MISSES)
    plain, plain_err = run(tolerance=0.02, max_steps=2916)
    assert plain.quadrature_error <= 0.02 < plain_err  # the estimate held, the truth did not
    safe, safe_err = run(tolerance=0.02, max_steps=2916, tolerance_safety=TOLERANCE_SAFETY_BOUND)
    assert safe.steps > plain.steps and safe.gradient_evaluations > plain.gradient_evaluations
    assert TOLERANCE_SAFETY_BOUND * safe.quadrature_error <= 0.02 and safe_err <= 0.02
    for seed in range(4):
        case = _relu_case(kitti_mini, seed)
        for tol in (0.05, 0.01, 0.005):
            fa, err = case(tolerance=tol, max_steps=2916, tolerance_safety=TOLERANCE_SAFETY_BOUND)
            assert TOLERANCE_SAFETY_BOUND * fa.quadrature_error <= tol and err <= tol, (seed, tol, fa.steps, err)


def test_the_cache_key_changes_with_the_safety_factor(tiny_checkpoints, kitti_mini):
    from avo_xai.models.registry import load_model

    model, ckpt = load_model(str(tiny_checkpoints["avo"]))
    stack = _stack(kitti_mini, tuple(ckpt.input_size))

    def key(settings):
        return AttributionCache._model_key(SequenceExplainer(model, ckpt, settings, name="avo"), stack)

    tol = key(AttributionSettings(tolerance=0.01))
    assert key(AttributionSettings(tolerance=0.01, tolerance_safety=3)) != tol
    assert key(AttributionSettings(tolerance=0.01, tolerance_safety=1)) == tol  # the keys of before stay
    assert key(AttributionSettings(steps=8, tolerance_safety=3)) == key(AttributionSettings(steps=8))  # not used


# ----------------------------------------------------------------------------- trust


def test_trust_checks_lags_without_lags_is_one_line(kitti_mini, tiny_checkpoints, tmp_path, capsys):
    """``trust --checks lags`` without ``--lags K`` exited 0 with an empty trust.csv."""
    out = tmp_path / "t"
    rc = _run("trust", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
              tiny_checkpoints["avo"], "--checks", "lags", "--out", out)
    line = one_error_line(capsys.readouterr().err)
    assert rc == 1 and "--checks lags" in line and "needs --lags K" in line
    assert not out.exists()
    rc = _run("trust", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
              tiny_checkpoints["avo"], "--checks", "memory", "--no-memory", "--out", out)
    assert rc == 1 and "--no-memory" in one_error_line(capsys.readouterr().err)


class StartState(torch.nn.Module):
    """A recurrent model whose initial state is not zero, and whose estimate reads both the pair
    and the state (as a trained LSTM starts from a learned state)."""

    input_size = (16, 48)
    context = "sequence"

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(5)
        self.conv = torch.nn.Conv2d(6, 4, 5, stride=4)
        self.mix = torch.nn.Parameter(torch.randn(4) * 0.8)

    def initial_state(self, batch, like):
        return torch.full((batch, 4), 0.7, dtype=like.dtype, device=like.device)

    def step(self, pair, state):
        h = torch.tanh(torch.tanh(self.conv(pair)).mean(dim=(2, 3)) + 0.9 * state)
        tz = (h * self.mix).sum(1) + (h ** 2).sum(1)
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), h


def test_the_lag_profile_starts_the_older_state_where_the_memory_check_does(kitti_mini):
    """With ``memory_state_baseline='start'`` the memory check's path starts at the model's
    initial state; the lag profile's older state started at zeros whatever it said. Lags 0 is
    the memory check's own path: the same F(baseline), pair and memory parts."""
    model = as_vo_model(StartState(), "start")
    card = ModelCard(kind="test", arch="start", path=None, sha256=None, input_size=model.input_size)
    stack = _stack(kitti_mini, model.input_size)
    context = run_context(model, stack)
    settings = AttributionSettings(target="tz", baseline="black", steps=32)
    baselines = {}
    for kind in ("start", "zero"):
        ctx = TrustContext(name="start", model=model, card=card, stack=stack, frames=range(5, 7), settings=settings,
                           trust=TrustSettings(lags=2, memory_state_baseline=kind), context=context)
        memory = MemoryAttribution(model, card, target="tz", steps=32, state_baseline=kind, name="start").explain(
            stack, ctx.frames, context=context, progress=False)
        for t in ctx.frames:
            sums, f_x, f_b, _ = attribute_lags(ctx, t, 0, 32)  # the default: the memory check's baseline
            m = memory.frame(t)
            assert f_x == pytest.approx(m.f_input, rel=1e-6) and f_b == pytest.approx(m.f_baseline, rel=1e-6)
            assert sums[0] == pytest.approx(m.pair_sum, rel=1e-4, abs=1e-7)
            assert sums[STATE_LAG] == pytest.approx(m.memory_sum, rel=1e-4, abs=1e-7)
        # two lags back: the window's first pair starts from the baseline state too
        _, _, f_b, _ = attribute_lags(ctx, 6, 2, 32)
        state = model.initial_state(1, torch.zeros(1, 6, *model.input_size))
        if kind == "zero":
            state = torch.zeros_like(state)
        black = model.preprocess(torch.zeros(1, 3, *model.input_size))
        with torch.no_grad():
            for _ in range(3):
                xi, state = model.step(torch.cat([black, black], 1), state)
        assert f_b == pytest.approx(float(xi[0, 2]), rel=1e-6)
        baselines[kind] = f_b
        assert TrustSettings(lags=2, memory_state_baseline=kind).to_dict()["lags_state_baseline"] == kind
    assert baselines["start"] != pytest.approx(baselines["zero"], rel=1e-3)  # the test tells them apart
    assert TrustSettings(lags=0).to_dict()["lags_state_baseline"] is None


# ----------------------------------------------------------------------------- OpenCV, the cache


@pytest.mark.parametrize("content", [b"not an image at all", b"\x89PNG\r\n\x1a\n" + b"x" * 40, None])
def test_a_damaged_image_in_a_result_folder_is_our_line_alone(content, tmp_path, capfd):
    """OpenCV logged "[ERROR:0@0.1] global grfmt_png.cpp ... IHDR chunk shall be first" (or
    "[ WARN:0@0.1] ... can't open/read file") on stderr beside avo-xai's own message."""
    import cv2

    import avo_xai.analyses.saliency  # noqa: F401  (registers the saliency kind)
    from avo_xai._opencv import read_image
    from avo_xai.report.folder import ResultFolder
    from avo_xai.report.frame_viewer import _jpeg_uri

    level = cv2.utils.logging.getLogLevel()
    path = tmp_path / "000003.png"
    if content is not None:
        path.write_bytes(content)
    assert read_image(path) is None
    folder = ResultFolder(tmp_path, manifest={"kind": "saliency", "parameters": {}})
    for read in (folder.image, folder.png_uri, _jpeg_uri):
        with pytest.raises(ResultError, match="is not a readable image"):
            read(path)
    err = capfd.readouterr().err
    assert "WARN" not in err and "ERROR" not in err and "libpng" not in err, err
    assert cv2.utils.logging.getLogLevel() == level  # OpenCV's own level is back after each read


def test_a_cache_that_cannot_be_written_says_it_still_reads(kitti_mini, tiny_checkpoints, tmp_path):
    """The warning said "computing without caching" while the frames already cached still came
    from it: it says what is skipped (storing) and what is not (reading)."""
    from avo_xai.analyses.saliency import run_saliency
    from avo_xai.models.vonet.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    seq = KittiOdometry(kitti_mini).sequence("06")
    settings = AttributionSettings(steps=4, warn_above=float("inf"))
    cache = AttributionCache(tmp_path / "cache")
    run_saliency({"avo": (ckpt.build_model(), ckpt)}, seq, range(4, 6), settings, cache=cache, progress=False)
    (entry,) = cache.root.glob("*/000005-*.npz")
    entry.unlink()
    entry.mkdir()  # frame 5 is computed again and cannot be stored
    again = AttributionCache(cache.root)
    with pytest.warns(UserWarning) as caught:
        run = run_saliency({"avo": (ckpt.build_model(), ckpt)}, seq, range(4, 6), settings, cache=again,
                           progress=False)
    (message,) = [str(w.message) for w in caught if "attribution cache" in str(w.message)]
    assert run.cache_hits == 1  # frame 4 came from the cache all the same
    assert "computing without caching" not in message
    assert "new attributions and states are not stored" in message and "already holds is still read" in message
