"""Block-bootstrap intervals: coverage on synthetic series with a known mean, pairing, ratios,
determinism, the resampling itself, model tables and the deletion-AUC comparison."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.signal import lfilter

from avo_xai.stats import bootstrap as iv
from avo_xai.stats.bootstrap import (
    FrameStatistic,
    Interval,
    auc_differences,
    auto_block_length,
    block_bootstrap,
    block_indices,
    default_block,
    entropy_bits,
    frame_differences,
    mean,
    model_intervals,
    paired_difference,
    ratio_of_means,
)
from avo_xai.analyses.moving import moving_differences, moving_summary
from avo_xai.errors import AvoXaiError


def ar1(seed: int, count: int, n: int, phi: float, mu: float = 0.0) -> np.ndarray:
    """``count`` stationary AR(1) series of length ``n`` with mean ``mu`` (rows)."""
    e = np.random.default_rng(seed).standard_normal((count, n + 100))
    return mu + lfilter([1.0], [1.0, -phi], e, axis=1)[:, 100:]


def coverage(series: np.ndarray, mu: float, **kwargs) -> float:
    hits = [block_bootstrap(mean, x, seed=k, **kwargs) for k, x in enumerate(series)]
    return float(np.mean([h.low <= mu <= h.high for h in hits]))


def test_block_interval_covers_the_known_mean_of_ar1_series_about_95_percent():
    """300 AR(1) series (phi 0.5) of 250 frames with mean 2: the 95 % interval covers 2 in
    about 95 % of them."""
    c = coverage(ar1(1, 300, 250, 0.5, mu=2.0), 2.0)
    assert 0.90 <= c <= 0.99


def test_block_interval_covers_the_mean_of_iid_series():
    c = coverage(ar1(2, 300, 50, 0.0, mu=-1.0), -1.0)
    assert 0.90 <= c <= 0.99


def test_naive_iid_bootstrap_undercovers_correlated_series_the_block_one_does_not():
    series = ar1(3, 200, 100, 0.8, mu=0.5)
    naive = coverage(series, 0.5, block=1, expand=False)
    block = coverage(series, 0.5)
    assert naive < 0.6 and block > 0.8 and block - naive > 0.3


def test_automatic_block_grows_with_autocorrelation_and_can_be_overridden():
    lengths = [auto_block_length(ar1(4, 1, 400, phi)[0]) for phi in (0.0, 0.5, 0.9)]
    assert lengths[0] <= 3 and lengths[0] < lengths[1] < lengths[2]
    assert auto_block_length(np.full(50, 3.0)) == 1
    x = ar1(5, 1, 90, 0.9)[0]
    assert default_block(x) <= 30  # at least three blocks
    assert block_bootstrap(mean, x, block=7).block == 7
    assert block_bootstrap(mean, x).block == default_block(x)


def test_paired_difference_finds_a_real_shift_and_none_where_there_is_none():
    """A strong common component (the frames' shared difficulty) hides a shift of 0.3 between
    separate intervals; the paired one resamples the same frames and finds it."""
    common = 3.0 * ar1(6, 1, 120, 0.8)[0]
    a = common + 0.3 + 0.2 * ar1(7, 1, 120, 0.3)[0]
    b = common + 0.2 * ar1(8, 1, 120, 0.3)[0]
    d = paired_difference(mean, [a], [b])
    assert d.significant and not d.holds_zero and d.low > 0 and d.estimate == pytest.approx(a.mean() - b.mean())
    ia, ib = block_bootstrap(mean, a), block_bootstrap(mean, b)
    assert ia.low < ib.high and ib.low < ia.high  # separate intervals overlap
    # no shift: the paired interval holds 0 in most of 100 pairs
    triples = zip(3 * ar1(9, 100, 80, 0.8), ar1(10, 100, 80, 0.3), ar1(11, 100, 80, 0.3))
    nulls = [paired_difference(mean, [c + 0.2 * e1], [c + 0.2 * e2], seed=k).holds_zero
             for k, (c, e1, e2) in enumerate(triples)]
    assert np.mean(nulls) >= 0.88


def test_intervals_are_deterministic_by_seed():
    x = ar1(12, 1, 60, 0.5)[0]
    assert block_bootstrap(mean, x, seed=3) == block_bootstrap(mean, x, seed=3)
    assert block_bootstrap(mean, x, seed=3).low != block_bootstrap(mean, x, seed=4).low


def test_ratio_statistic_is_recomputed_on_resampled_rows():
    """mean(num) / mean(den), not the mean of per-frame ratios; its interval covers the true
    ratio (2 / 4) in most series."""
    num, den = ar1(13, 150, 150, 0.6, mu=2.0), ar1(14, 150, 150, 0.6, mu=4.0)
    first = block_bootstrap(ratio_of_means, num[0], den[0])
    assert first.estimate == pytest.approx(num[0].mean() / den[0].mean())
    assert first.estimate != pytest.approx((num[0] / den[0]).mean(), rel=1e-6)
    hits = [block_bootstrap(ratio_of_means, a, d, seed=k) for k, (a, d) in enumerate(zip(num, den))]
    assert 0.88 <= np.mean([h.low <= 0.5 <= h.high for h in hits]) <= 0.99


def test_moving_summary_interval_is_of_the_ratio_over_frames_with_moving_objects():
    rng = np.random.default_rng(15)
    n = 60
    area = np.where(np.arange(n) % 3 == 0, 0.0, rng.uniform(0.05, 0.15, n))  # a third without moving objects
    share = np.where(area > 0, 0.5 * area + rng.normal(0, 0.01, n), rng.uniform(0, 0.2, n))
    table = pd.DataFrame({"model": "m", "frame": np.arange(n), "moving_share": share, "moving_area": area})
    s = moving_summary(table).iloc[0]
    seen = area > 0
    assert s["share_to_area_ratio"] == pytest.approx(share[seen].mean() / area[seen].mean())
    assert s["ci_low"] < s["share_to_area_ratio"] < s["ci_high"] and s["ci_high"] - s["ci_low"] < 0.3


def test_block_indices_are_circular_blocks_that_draw_every_frame_equally():
    n, block = 23, 5
    idx = block_indices(n, block, 4000, np.random.default_rng(0))
    assert idx.shape == (4000, n) and idx.min() >= 0 and idx.max() < n
    steps = np.diff(idx[:, :block], axis=1) % n
    assert (steps == 1).all()  # a block is consecutive frames, wrapping past the last
    freq = np.bincount(idx.ravel(), minlength=n) / idx.size
    assert np.abs(freq * n - 1).max() < 0.05  # first and last frames as often as the middle ones


def test_statistic_is_called_on_batches_and_chunking_does_not_change_the_result(monkeypatch):
    calls = []

    def counting_mean(x):
        calls.append(x.shape)
        return x.mean(axis=1)

    x = ar1(16, 1, 50, 0.5)[0]
    full = block_bootstrap(counting_mean, x, n_boot=2000)
    assert len(calls) == 2 and calls[1] == (2000, 50)  # the estimate, then one batch
    monkeypatch.setattr(iv, "_CHUNK_ELEMENTS", 50 * 128)
    calls.clear()
    chunked = block_bootstrap(counting_mean, x, n_boot=2000)
    assert len(calls) > 10 and chunked == full


def test_interval_properties_and_undefined_intervals():
    assert Interval(0.1, -0.2, 0.3).holds_zero and not Interval(0.1, -0.2, 0.3).significant
    assert Interval(-0.5, -0.9, -0.1).significant and not Interval(-0.5, -0.9, -0.1).holds_zero
    one = block_bootstrap(mean, np.array([1.0]))
    assert one.estimate == 1.0 and np.isnan(one.low) and not one.significant and not one.holds_zero
    assert "95 % CI" in Interval(-0.12, -0.3, 0.05).describe()


@pytest.mark.parametrize("call, words", [
    (lambda: block_bootstrap(mean, np.arange(5.0), np.arange(4.0)), "differ in length"),
    (lambda: block_bootstrap(mean, np.arange(5.0), block=6), "block length 6"),
    (lambda: block_bootstrap(mean, np.arange(5.0), level=95), "level 95"),
    (lambda: block_bootstrap(mean, np.array([])), "no frames"),
    (lambda: block_bootstrap(mean, np.array([1.0, np.nan, 2.0])), "NaN"),
    (lambda: paired_difference(mean, [np.arange(5.0)], []), "same per-frame arrays"),
])
def test_bad_arguments_raise_one_line_errors(call, words):
    with pytest.raises(AvoXaiError, match=words):
        call()


def test_entropy_of_indicators_matches_the_plug_in_entropy():
    cats = np.array([0, 0, 1, 2, 2, 2, 1, 0])
    ind = [(cats == k).astype(float)[None] for k in range(3)]
    p = np.bincount(cats) / len(cats)
    assert entropy_bits(*ind)[0] == pytest.approx(-(p * np.log2(p)).sum())


def test_frame_differences_match_frames_by_index_not_by_row_order():
    rng = np.random.default_rng(17)
    frames = np.arange(40)
    a = pd.DataFrame({"model": "a", "frame": frames, "v": rng.normal(1.0, 0.1, 40)})
    b = pd.DataFrame({"model": "b", "frame": frames, "v": a["v"] - 0.5 + rng.normal(0, 0.01, 40)})
    stats = {"mean_v": FrameStatistic(("v",), mean)}
    ordered = frame_differences(pd.concat([a, b]), stats)
    mixed = pd.concat([a.sample(frac=1, random_state=1), b.drop(index=[5]).sample(frac=1, random_state=2)])
    shuffled = frame_differences(mixed, stats)
    assert ordered.loc[0, "frames"] == 40 and shuffled.loc[0, "frames"] == 39
    assert ordered.loc[0, "difference"] == pytest.approx(0.5, abs=0.01) and bool(ordered.loc[0, "significant"])
    keep = frames != 5
    assert shuffled.loc[0, "difference"] == pytest.approx(a["v"][keep].mean() - b["v"][keep].mean())
    m = model_intervals(pd.concat([a, b]), stats)
    assert list(m["model"]) == ["a", "b"]
    assert (m["ci_low"] < m["estimate"]).all() and (m["estimate"] < m["ci_high"]).all()


def test_moving_differences_between_every_pair_of_models():
    rng = np.random.default_rng(18)
    rows = []
    for model, scale in (("avo", 0.5), ("deepvo", 1.0), ("other", 1.0)):
        area = rng.uniform(0.05, 0.1, 50)
        rows.append(pd.DataFrame({"model": model, "frame": np.arange(50), "moving_area": area,
                                  "moving_share": scale * area * rng.uniform(0.9, 1.1, 50)}))
    d = moving_differences(pd.concat(rows, ignore_index=True)).set_index(["model_a", "model_b"])
    assert list(d.index) == [("avo", "deepvo"), ("avo", "other"), ("deepvo", "other")]
    assert bool(d.loc[("avo", "deepvo"), "significant"]) and d.loc[("avo", "deepvo"), "ci_high"] < 0
    assert not bool(d.loc[("deepvo", "other"), "significant"])


def test_auc_differences_per_setting_model_and_order():
    rng = np.random.default_rng(19)
    rows = []
    for model in ("avo", "deepvo"):
        for f in range(40):
            base = 0.5 + 0.1 * np.sin(f / 5)
            rows.append((model, "ig", f, "deletion", "morf", "blur", base - 0.2 + rng.normal(0, 0.02)))
            for _ in range(3):  # several random orders per frame
                rows.append((model, "ig", f, "deletion", "random", "blur", base + rng.normal(0, 0.02)))
    table = pd.DataFrame(rows, columns=["model", "method", "frame", "kind", "order", "replacement", "auc"])
    out = auc_differences(table)
    means = out.means.set_index(["order", "model"])
    assert len(out.means) == 4 and (out.means["frames"] == 40).all()
    rnd = table[(table["model"] == "avo") & (table["order"] == "random")]
    assert means.loc[("random", "avo"), "mean_auc"] == pytest.approx(rnd["auc"].mean())
    assert (out.means["ci_low"] < out.means["mean_auc"]).all() and (out.means["mean_auc"] < out.means["ci_high"]).all()
    assert len(out.models) == 2 and not out.models["significant"].any()  # the models do not differ
    orders = out.orders.set_index("model")
    assert list(orders["order_a"]) == ["morf", "morf"] and orders["significant"].all()
    assert orders.loc["avo", "difference"] == pytest.approx(-0.2, abs=0.02) and (orders["ci_high"] < 0).all()
    with pytest.raises(AvoXaiError, match="auc"):
        auc_differences(table.drop(columns="auc"))
