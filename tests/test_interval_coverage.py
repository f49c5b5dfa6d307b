"""Intervals that hold their 95 % (issue 34): the coverage simulation at the sizes that print an
interval, no interval and no verdict below them (in the statistics, the CSVs, the command line,
the report and the forest plot), and paired differences blocked on the difference itself."""

from __future__ import annotations

import math

import matplotlib
import numpy as np
import pandas as pd
import pytest

from avo_xai.cli.main import main
from avo_xai.data.synthetic import SequenceSpec, write_sequence
from avo_xai.report.folder import difference_sentence
from avo_xai.stats.bootstrap import (
    COVERAGE_TARGET,
    MIN_INTERVAL_FRAMES,
    TOO_FEW_FRAMES,
    FrameStatistic,
    ar1_series,
    block_bootstrap,
    default_block,
    describe_bounds,
    frame_differences,
    influence_values,
    interval_coverage,
    mean,
    model_intervals,
    paired_difference,
    ratio_of_means,
)

matplotlib.use("Agg")

#: one-sided 99 % normal quantile: the allowance for the Monte-Carlo error of the replications
Z = 2.33


def _cli(*args):
    return main([str(a) for a in args])


def _allowance(replications: int) -> float:
    return Z * math.sqrt(COVERAGE_TARGET * (1 - COVERAGE_TARGET) / replications)


@pytest.mark.parametrize("frames, replications", [(MIN_INTERVAL_FRAMES, 1000), (12, 1000), (20, 1000), (50, 300),
                                                  (150, 300)])
def test_the_interval_of_the_mean_covers_at_every_size_that_prints_one(frames, replications):
    """The simulation of benchmarks/interval_coverage.py (which runs 2000 replications a size) at
    sizes that print an interval: AR(1) series (phi 0.5), the interval of the mean exactly as
    block_bootstrap makes it. The measured coverage has a Monte-Carlo standard error of
    sqrt(0.93 * 0.07 / replications), so the test asks for COVERAGE_TARGET less Z of them: a
    rule whose coverage reaches the target passes with a seed of any luck, while the former
    interval (percentile, twice the Politis-White block, near 0.83 from 9 to 20 frames) fails.
    Fewer replications at the larger sizes, where each costs more. The seed is fixed, so the
    test is deterministic."""
    c = interval_coverage(frames, phi=0.5, replications=replications, seed=7)
    assert c.coverage >= COVERAGE_TARGET - _allowance(replications), c
    assert c.replications == replications and c.mean_width > 0


def test_one_frame_fewer_than_the_minimum_would_not_cover():
    """The minimum is where coverage starts, not a guess: one frame below it the same interval
    covers clearly less than the target (by more than Z standard errors)."""
    c = interval_coverage(MIN_INTERVAL_FRAMES - 1, phi=0.5, replications=1000, seed=7)
    assert c.coverage < COVERAGE_TARGET - _allowance(1000), c


def test_the_simulation_is_seeded_and_counts_a_missing_interval_as_a_miss():
    a = interval_coverage(12, replications=40, seed=3)
    assert a == interval_coverage(12, replications=40, seed=3)
    # the former minimum-free three-frame interval: nearly [min, max], it misses often
    three = interval_coverage(3, replications=200, seed=3, expand=False)
    assert three.coverage < 0.8
    x = ar1_series(2, 500, 0.5, np.random.default_rng(0))
    assert x.shape == (2, 500) and abs(np.corrcoef(x[0, 1:], x[0, :-1])[0, 1] - 0.5) < 0.12


def test_fewer_frames_than_the_minimum_give_the_mean_and_no_interval_or_verdict():
    x = ar1_series(1, MIN_INTERVAL_FRAMES, 0.5, np.random.default_rng(1))[0]
    few = block_bootstrap(mean, x[:-1])
    assert few.estimate == pytest.approx(x[:-1].mean()) and math.isnan(few.low) and math.isnan(few.high)
    assert few.note == TOO_FEW_FRAMES and few.verdict == TOO_FEW_FRAMES and not few.significant
    assert few.describe() == f"{few.estimate:.3g} ({TOO_FEW_FRAMES})"
    enough = block_bootstrap(mean, x)
    assert enough.defined and enough.low < enough.estimate < enough.high and enough.note == ""
    assert enough.verdict in ("significant", "no significant difference")
    d = paired_difference(mean, [x[:3] + 1.0], [x[:3]])  # three pairs that differ by exactly 1
    assert d.estimate == pytest.approx(1.0) and not d.defined and "significant" not in d.verdict


def test_a_ratio_over_few_frames_with_moving_objects_has_no_interval():
    """A ratio of means over the frames with moving objects counts only those frames."""
    n = 40
    share = np.linspace(0.1, 0.2, n)
    area = np.where(np.arange(n) < 5, 0.1, 0.0)  # a car in 5 of 40 frames
    stat = {"ratio": FrameStatistic(("share", "area"), ratio_of_means, over="area")}
    table = pd.DataFrame({"model": "m", "frame": np.arange(n), "share": share, "area": area})
    row = model_intervals(table, stat).iloc[0]
    assert row["frames"] == n and np.isnan(row["ci_low"]) and row["note"] == TOO_FEW_FRAMES
    table["area"] = 0.1
    assert model_intervals(table, stat).iloc[0]["note"] == ""


def _three_pair_effects(frames: int) -> pd.DataFrame:
    rng = np.random.default_rng(4)
    rows = []
    for model, level in (("avo", 0.013), ("deepvo", 0.018)):
        for t in range(100, 100 + frames):
            rows.append({"model": model, "frame": t, "v": level + rng.normal(0, 0.002)})
    return pd.DataFrame(rows)


def test_tables_of_three_frames_keep_their_columns_with_empty_bounds_and_a_note(tmp_path):
    stats = {"delta_trans_m": FrameStatistic(("v",), mean)}
    t = _three_pair_effects(3)
    m = model_intervals(t, stats)
    d = frame_differences(t, stats)
    assert m[["ci_low", "ci_high"]].isna().all().all() and (m["note"] == TOO_FEW_FRAMES).all()
    assert d.loc[0, "difference"] == pytest.approx(t[t.model == "avo"].v.mean() - t[t.model == "deepvo"].v.mean())
    assert d.loc[0, "significant"] is None and d.loc[0, "note"] == TOO_FEW_FRAMES
    d.to_csv(tmp_path / "d.csv", index=False)
    back = pd.read_csv(tmp_path / "d.csv")
    sentence = difference_sentence(back.iloc[0])
    assert sentence.endswith(f"({TOO_FEW_FRAMES})") and "significant" not in sentence and "CI" not in sentence
    old = back.drop(columns="note")  # a folder written before the note: its NaN bounds still say why
    assert difference_sentence(old.iloc[0]) == sentence
    long = frame_differences(_three_pair_effects(60), stats)
    assert long.loc[0, "note"] == "" and bool(long.loc[0, "significant"])  # 0.005 apart, noise 0.002
    assert difference_sentence(long.iloc[0]).endswith(": significant")
    assert describe_bounds(0.0134, float("nan"), float("nan"), unit=" m") == f"0.0134 m ({TOO_FEW_FRAMES})"


def test_paired_differences_take_their_block_from_the_difference():
    """A slowly changing difficulty both models share (an AR(1) of phi 0.98) plus each its own
    white noise, 20 such pairs of 300 frames: the sides need long blocks, the per-frame
    difference (noise only) short ones, and its intervals are narrower than with the sides'
    block (on average over the pairs: one interval's width is itself noisy)."""
    rng = np.random.default_rng(11)
    by_diff, by_sides, diff_blocks, side_blocks = [], [], [], []
    for k in range(20):
        shared = 3.0 * ar1_series(1, 300, 0.98, rng)[0]
        a = shared + 0.3 + 0.5 * rng.standard_normal(300)
        b = shared + 0.5 * rng.standard_normal(300)
        if k == 0:
            assert np.allclose(influence_values(lambda x, y: mean(x) - mean(y), a, b), a - b)
        d = paired_difference(mean, [a], [b], seed=k)
        sides = default_block(a, b)
        s = paired_difference(mean, [a], [b], block=sides, seed=k)
        assert d.estimate == pytest.approx(a.mean() - b.mean()) and d.low <= d.estimate <= d.high
        by_diff.append(d.high - d.low)
        by_sides.append(s.high - s.low)
        diff_blocks.append(d.block)
        side_blocks.append(sides)
    assert max(diff_blocks) <= 15 and np.median(side_blocks) >= 60, (diff_blocks, side_blocks)
    assert np.mean(by_diff) < 0.8 * np.mean(by_sides), (np.mean(by_diff), np.mean(by_sides))


def test_the_forest_plot_draws_a_row_without_an_interval_as_its_mean_alone():
    from avo_xai.trust.report import interval_rows
    from avo_xai.viz.forest_plot import forest_plot

    stats = {"share": FrameStatistic(("v",), mean)}
    t = _three_pair_effects(3)
    rows = interval_rows("memory", model_intervals(t, stats), frame_differences(t, stats))
    assert (rows["note"] == TOO_FEW_FRAMES).all() and rows[["ci_low", "ci_high"]].isna().all().all()
    fig = forest_plot(rows)
    ax = fig.axes[0]
    assert not ax.collections or all(len(c.get_segments()) == 0 for c in ax.collections)  # no bars
    assert all("too few frames" in tick.get_text() for tick in ax.get_yticklabels())
    points = [line for line in ax.get_lines() if len(line.get_xdata())]
    means = rows[rows.kind == "interval"].estimate
    assert len(points) == 1 and np.allclose(sorted(points[0].get_xdata()), sorted(means))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A small generated root with traffic (30 frames), for the command."""
    root = tmp_path_factory.mktemp("world")
    write_sequence(SequenceSpec("01", 30, 64, 208, seed=3, traffic=3.0), root, workers=1, progress=False)
    return root


def test_counterfactual_on_three_pairs_prints_the_means_and_too_few_frames(world, tiny_checkpoints, tmp_path, capsys):
    """``counterfactual --frames 100:103`` in small: three pairs, two models. The summary gives
    each mean and says there are too few frames for an interval; no line claims a significant
    difference or its absence; the CSVs keep their columns with empty bounds; the report says so."""
    out = tmp_path / "cf3"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert _cli("counterfactual", "--seq", "01", "--frames", "10:13", "--kitti-root", world, "--edit",
                "remove-moving", "--models", models, "--out", out) == 0, capsys.readouterr().err
    said = capsys.readouterr().out
    lines = [s for s in said.splitlines() if s.startswith("remove-moving")]
    assert lines and all(TOO_FEW_FRAMES in s for s in lines), said
    assert "significant" not in said and "CI" not in said
    summary = pd.read_csv(out / "effect_summary.csv")
    assert {"estimate", "ci_low", "ci_high", "note"} <= set(summary.columns)
    assert summary["estimate"].notna().any() and summary[["ci_low", "ci_high"]].isna().all().all()
    diffs = pd.read_csv(out / "effect_differences.csv")
    assert diffs["significant"].isna().all() and (diffs["note"] == TOO_FEW_FRAMES).all()
    html = (out / "report.html").read_text()
    assert TOO_FEW_FRAMES in html and ": significant" not in html and "no significant difference" not in html


def _effects(frames: int) -> pd.DataFrame:
    """effects.csv's columns for two models over ``frames`` pairs, the removed objects costing
    the second model more."""
    from avo_xai.analyses.counterfactual import EFFECT_COLUMNS

    rng = np.random.default_rng(5)
    rows = []
    for model, effect in (("avo", 0.013), ("deepvo", 0.018)):
        for t in range(100, 100 + frames):
            r = {c: 0.0 for c in EFFECT_COLUMNS}
            r.update(model=model, frame=t, edit="remove-moving", context="original", moving_area=0.1,
                     edited_area=0.1, orig_trans_m=1.0, delta_trans_m=effect + rng.normal(0, 0.002),
                     trans_error_change_m=rng.normal(0, 0.002))
            rows.append(r)
    return pd.DataFrame(rows)


@pytest.mark.parametrize("frames", [3, 40])
def test_the_counterfactual_summary_prints_intervals_only_on_enough_pairs(frames, capsys):
    """The command's summary lines from a run's effects: on 3 pairs the means and "too few
    frames for an interval", no verdict; on 40 the intervals and the verdict of each difference."""
    from avo_xai.analyses.counterfactual import effect_differences, effect_summary
    from avo_xai.cli.counterfactual_cmd import _echo_summary

    class Run:
        effects = _effects(frames)

        def summary(self):
            return effect_summary(self.effects)

        def differences(self):
            return effect_differences(self.effects)

    _echo_summary(Run())
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and lines[0].startswith("remove-moving, avo: the estimate moves 0.01")
    if frames == 3:
        assert all(s.endswith(f"({TOO_FEW_FRAMES})") for s in lines), lines
        assert not any("significant" in s or "CI" in s for s in lines)
    else:
        assert all("95 % CI" in s and TOO_FEW_FRAMES not in s for s in lines), lines
        assert lines[2].startswith("remove-moving: delta_trans_m, avo - deepvo: -0.005") and \
            lines[2].endswith(": significant")
        assert lines[3].endswith(": no significant difference")


def test_the_moving_object_share_says_too_few_frames_on_the_command_line(tmp_path, capsys):
    """consistency's moving-object lines: a car in view in 5 of 30 frames gives the ratio and
    "too few frames for an interval" (the ratio is over those 5), and the model difference no
    verdict; in view in all 30, the interval."""
    from avo_xai.analyses.moving import moving_differences, moving_summary
    from avo_xai.cli._analysis import echo_moving_share

    rng = np.random.default_rng(8)
    for seen, words in ((5, TOO_FEW_FRAMES), (30, "95 % CI")):
        rows = []
        for model, scale in (("avo", 0.5), ("deepvo", 1.0)):
            area = np.where(np.arange(30) < seen, rng.uniform(0.05, 0.1, 30), 0.0)
            rows.append(pd.DataFrame({"model": model, "frame": np.arange(30), "moving_area": area,
                                      "moving_share": scale * area * rng.uniform(0.9, 1.1, 30)}))
        table = pd.concat(rows, ignore_index=True)
        moving_summary(table).to_csv(tmp_path / "moving_share_summary.csv", index=False)
        moving_differences(table).to_csv(tmp_path / "moving_share_differences.csv", index=False)
        echo_moving_share(tmp_path)
        lines = capsys.readouterr().out.strip().splitlines()
        assert len(lines) == 3 and all(words in s for s in lines), lines
        assert ("significant" in lines[2]) == (seen == 30)
