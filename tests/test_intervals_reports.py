"""Intervals in the result folders and reports: the CSV columns, the sentences per comparison,
and result folders written before the intervals existed."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pandas as pd
import pytest

from avo_xai.analyses.moving import moving_differences, moving_summary
from avo_xai.cli._analysis import echo_moving_share
from avo_xai.cli.main import main
from avo_xai.report.sections import difference_sentence, sections

NEW_CSVS = ("differences.csv", "moving_share_differences.csv", "fluctuation_differences.csv")


def _cli(*args):
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def masks(tmp_path_factory, kitti_mini):
    """Label masks for kitti_mini: sky on top, road below, a building between, a 'car' driving right."""
    folder = tmp_path_factory.mktemp("masks")
    for f in range(16):
        m = np.full((370, 1226), 11, np.uint8)
        m[:110] = 23
        m[230:] = 7
        m[190:300, 300 + 15 * f:520 + 15 * f] = 26
        cv2.imwrite(str(folder / f"{f:06d}.png"), m)
    return folder


@pytest.fixture(scope="module")
def cons(tmp_path_factory, tiny_checkpoints, kitti_mini, masks):
    out = tmp_path_factory.mktemp("runs") / "cons"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert _cli("consistency", "--seg-masks", masks, "--seq", "06", "--frames", "1:14", "--kitti-root", kitti_mini,
                "--models", models, "--steps", "2", "--no-cache", "--out", out) == 0
    return out


@pytest.fixture(scope="module")
def loss(tmp_path_factory, tiny_checkpoints, kitti_mini, masks):
    out = tmp_path_factory.mktemp("runs") / "loss"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert _cli("loss", "--seq", "06", "--frames", "1:14", "--kitti-root", kitti_mini, "--models", models,
                "--seg-masks", masks, "--out", out) == 0
    return out


def _text(folder) -> str:
    return "\n".join(t for s in sections(folder) for t in s.text)


def test_consistency_csvs_carry_intervals_that_hold_the_estimate(cons):
    mv = pd.read_csv(cons / "moving_share_summary.csv")
    assert {"ci_low", "ci_high"} <= set(mv.columns) and mv[["ci_low", "ci_high"]].notna().all().all()
    assert (mv["ci_low"] <= mv["share_to_area_ratio"]).all() and (mv["share_to_area_ratio"] <= mv["ci_high"]).all()
    assert (mv["ci_high"] > mv["ci_low"]).all()  # 13 frames of a moving car: a real interval
    s = pd.read_csv(cons / "summary.csv")
    assert {"ci_low", "ci_high", "entropy_ci_low", "entropy_ci_high"} <= set(s.columns)
    assert (s["ci_low"] <= s["switch_rate"]).all() and (s["switch_rate"] <= s["ci_high"]).all()
    d = pd.read_csv(cons / "moving_share_differences.csv")
    assert len(d) == 1 and list(d[["model_a", "model_b"]].iloc[0]) == list(mv["model"])
    assert d.loc[0, "difference"] == pytest.approx(mv["share_to_area_ratio"][0] - mv["share_to_area_ratio"][1])
    assert d.loc[0, "ci_low"] <= d.loc[0, "difference"] <= d.loc[0, "ci_high"]
    diffs = pd.read_csv(cons / "differences.csv")
    assert list(diffs["statistic"]) == ["switch_rate", "entropy_bits"]
    assert diffs["difference"].tolist() == pytest.approx([s["switch_rate"][0] - s["switch_rate"][1],
                                                          s["entropy_bits"][0] - s["entropy_bits"][1]], abs=1e-12)
    html = (cons / "report.html").read_text()
    assert difference_sentence(d.drop(columns="statistic").iloc[0]) in html


def test_loss_csvs_carry_intervals_and_the_report_a_sentence_per_statistic(loss):
    fl = pd.read_csv(loss / "fluctuation.csv")
    for stat in ("mean_loss", "std_loss", "mean_t_err_m", "mean_r_err_deg"):
        assert (fl[f"{stat}_ci_low"] <= fl[stat]).all() and (fl[stat] <= fl[f"{stat}_ci_high"]).all(), stat
    d = pd.read_csv(loss / "fluctuation_differences.csv")
    assert list(d["statistic"]) == ["mean_loss", "std_loss", "mean_t_err_m", "mean_r_err_deg"]
    assert d.loc[0, "difference"] == pytest.approx(fl["mean_loss"][0] - fl["mean_loss"][1])
    html = (loss / "report.html").read_text()
    for _, r in d.iterrows():
        verdict = "significant" if r["ci_low"] > 0 or r["ci_high"] < 0 else "no significant difference"
        sentence = difference_sentence(r)
        assert sentence.startswith(f"{r['statistic']}, {r['model_a']} - {r['model_b']}: ") and sentence in html
        assert sentence.endswith(f"{r['ci_high']:.3g}]: {verdict}")


def test_report_says_no_significant_difference_exactly_when_the_interval_holds_zero(cons, tmp_path):
    folder = tmp_path / "cons"
    shutil.copytree(cons, folder)
    per_frame = pd.read_csv(cons / "moving_share.csv")
    a, b = per_frame["model"].unique()
    rows_a = per_frame[per_frame["model"] == a]
    same = pd.concat([rows_a, rows_a.assign(model=b)], ignore_index=True)  # b sees exactly what a sees
    moving_differences(same).to_csv(folder / "moving_share_differences.csv", index=False)
    ours = [t for t in _text(folder).splitlines() if t.startswith(f"{a} - {b}: ")]  # the ratio's sentence
    assert ours == [f"{a} - {b}: 0 [95 % CI 0, 0]: no significant difference"]
    halved = pd.concat([rows_a, rows_a.assign(model=b, moving_share=0.5 * rows_a["moving_share"])], ignore_index=True)
    d = moving_differences(halved)
    assert d.loc[0, "ci_low"] > 0  # a looks at the car twice as much as b
    d.to_csv(folder / "moving_share_differences.csv", index=False)
    ours = [t for t in _text(folder).splitlines() if t.startswith(f"{a} - {b}: ")]
    assert ours == [f"{a} - {b}: {d.loc[0, 'difference']:.3g} [95 % CI {d.loc[0, 'ci_low']:.3g}, "
                    f"{d.loc[0, 'ci_high']:.3g}]: significant"]
    moving_summary(halved).to_csv(folder / "moving_share_summary.csv", index=False)
    assert _cli("report", "--from", folder, "--out", tmp_path / "r.html") == 0
    assert ours[0] in (tmp_path / "r.html").read_text()


def test_result_folders_of_older_versions_still_render(cons, loss, tmp_path, capsys):
    old = []
    for src in (cons, loss):
        folder = tmp_path / src.name
        shutil.copytree(src, folder)
        for name in NEW_CSVS:
            (folder / name).unlink(missing_ok=True)
        for name in ("summary.csv", "moving_share_summary.csv", "fluctuation.csv"):
            if (folder / name).is_file():
                t = pd.read_csv(folder / name)
                t.drop(columns=[c for c in t.columns if "ci_" in c]).to_csv(folder / name, index=False)
        old.append(folder)
    capsys.readouterr()
    assert _cli("report", "--from", *old, "--out", tmp_path / "old.html") == 0, capsys.readouterr().err
    html = (tmp_path / "old.html").read_text()
    assert "Salient-category consistency" in html and "Loss trace" in html and "Moving-object share" in html
    assert "% CI" not in html and "block-bootstrap" not in html
    echo_moving_share(old[0])
    out = capsys.readouterr().out
    assert "attribution on moving objects" in out and "CI" not in out


def test_cli_prints_the_ratio_interval_and_the_model_difference(cons, capsys):
    echo_moving_share(cons)
    lines = capsys.readouterr().out.strip().splitlines()
    mv = pd.read_csv(cons / "moving_share_summary.csv")
    assert f"[95 % CI {mv['ci_low'][0]:.2f}, {mv['ci_high'][0]:.2f}]" in lines[0]
    assert len(lines) == 3 and lines[2].startswith("ratio ") and "95 % CI" in lines[2]
