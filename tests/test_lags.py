"""Memory by frame (issue 24): the lag attributions split each frame's F(x) - F(baseline) over
the current pair, the earlier pairs of the window and the older state, with completeness."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.attribution.engine import AttributionSettings
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.protocol import as_vo_model
from avo_xai.trust.base import TrustContext, TrustSettings
from avo_xai.trust.lags import STATE_LAG, attribute_lags


class TwoBack(torch.nn.Module):
    """Its estimate is the brightness change of the pair two steps back: the state is a FIFO of
    the last two pairs' features, and the step reads its older end."""

    input_size = (32, 96)
    context = "sequence"

    def initial_state(self, batch, like):
        return torch.zeros(batch, 2, device=like.device)

    def step(self, pair, state):
        f = 30.0 * (pair[:, 3:] - pair[:, :3]).mean(dim=(1, 2, 3)) + (pair[:, 3:] + 0.5).mean(dim=(1, 2, 3))
        tz = state[:, 1] ** 2 + state[:, 1]
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), torch.stack([f, state[:, 0]], 1)


def _ctx(module, kitti_mini, frames):
    model = as_vo_model(module, type(module).__name__)
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(frames.stop), model.input_size,
                            progress=False)
    settings = AttributionSettings(target="tz", baseline="black", steps=32)
    return TrustContext(name="m", model=model, card=type("Card", (), {"target_cov": None})(), stack=stack,
                        frames=frames, settings=settings, trust=TrustSettings(lags=4), context=run_context(model, stack))


def test_a_model_reading_the_pair_two_back_puts_all_mass_on_lag_2(kitti_mini):
    ctx = _ctx(TwoBack(), kitti_mini, range(7, 10))
    for t in ctx.frames:
        sums, f_x, f_b, maps = attribute_lags(ctx, t, 4, 32)
        assert sorted(sums) == [STATE_LAG, 0, 1, 2, 3, 4] and maps.shape[0] == 5
        gap = f_x - f_b
        assert abs(gap) > 1e-3
        assert sums[2] == pytest.approx(gap, rel=1e-3)
        for lag in (0, 1, 3, 4, STATE_LAG):
            assert abs(sums[lag]) <= 1e-6 * abs(gap)
        assert np.abs(maps[2]).sum() > 0 and np.abs(maps[0]).sum() == 0


def test_the_lags_stop_where_the_sequence_starts(kitti_mini):
    ctx = _ctx(TwoBack(), kitti_mini, range(2, 4))
    sums, *_ = attribute_lags(ctx, 2, 8, 8)
    assert sorted(sums) == [STATE_LAG, 0, 1]  # frame 2: pairs (1, 2) and (0, 1) only


@pytest.mark.slow
def test_trust_lags_on_the_builtin_data_with_completeness(tiny_checkpoints, tmp_path):
    """``avo-xai trust --lags 8 --seq 07 --frames 100:150`` on CI-sized settings: untrained tiny
    models, a few frames, few steps; every frame's lags sum to F(x) - F(baseline)."""
    out = tmp_path / "t"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = main(["trust", "--lags", "8", "--seq", "07", "--frames", "100:104", "--models", models, "--methods", "ig",
               "--checks", "coverage,lags,input_dependence", "--steps", "64", "--out", str(out)])
    assert rc == 0
    lags = pd.read_csv(out / "lags.csv")
    assert list(lags.columns) == ["model", "frame", "lag", "attribution", "f_input", "f_baseline"]
    assert set(lags["lag"]) == {-1, *range(9)} and lags["frame"].nunique() == 4
    per = lags.groupby(["model", "frame"]).agg(total=("attribution", "sum"), f=("f_input", "first"),
                                               b=("f_baseline", "first"))
    completeness = (per["total"] - (per["f"] - per["b"])).abs() / (per["f"] - per["b"]).abs()
    assert completeness.median() <= 0.1  # untrained tiny models with attention: far from linear
    summary = pd.read_csv(out / "lags_summary.csv")
    assert set(summary["statistic"]) == {f"lag {k}" for k in range(-1, 9)}
    assert (out / "lags.png").is_file() and (out / "lag_maps.png").is_file()
    assert json.loads((out / "manifest.json").read_text())["checks"] == ["coverage", "input_dependence", "lags"]
    assert "Memory by frame" in (out / "report.html").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["avo", "deepvo"])
def test_lags_of_the_shipped_models_are_complete(name, kitti_mini):
    """Nine pairs and the state of a shipped model, 50 steps: within 2 % of F(x) - F(baseline)."""
    from avo_xai.models.registry import load_model

    model, card = load_model(name)
    ctx = _ctx(model, kitti_mini, range(11, 13))
    ctx.card = card
    ctx.settings = AttributionSettings(target="trans_norm", baseline="black", steps=50)
    errors = []
    for t in ctx.frames:
        sums, f_x, f_b, _ = attribute_lags(ctx, t, 8, 50)
        assert sorted(sums) == [STATE_LAG, *range(9)]
        errors.append(abs(sum(sums.values()) - (f_x - f_b)) / abs(f_x - f_b))
    assert np.median(errors) <= 0.02
