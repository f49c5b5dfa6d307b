"""Loss traces, salient-category consistency, moving-object share and report assembly."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from avo_xai.analyses.consistency import category_table
from avo_xai.analyses.moving import moving_share, moving_summary
from avo_xai.attribution.result import AttributionResult, FrameAttribution
from avo_xai.cli.main import main


def _result(maps_prev, maps_cur, name="m"):
    frames = [FrameAttribution(t + 1, np.stack([p, 0 * p, 0 * p]), np.stack([c, 0 * c, 0 * c]), 1.0, 0.0, 0.0, 8)
              for t, (p, c) in enumerate(zip(maps_prev, maps_cur))]
    return AttributionResult(name, "avo", "", "06", "tz", "black", 8, maps_prev[0].shape, frames)


def test_category_masses_and_shares_by_hand():
    """Two frames of a 2x4 image: road on the left half, car on the right half."""
    labels = np.array([[7, 7, 26, 26], [7, 7, 26, 26]])
    prev = np.array([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]])
    cur = np.array([[0.0, 0.0, -3.0, 1.0], [0.0, 0.0, 0.0, 0.0]])  # |attr| counts, sign does not
    t = category_table(_result([prev], [cur]), lambda f, size: labels)
    by = t.set_index("category")
    assert by.loc[7, "mass"] == pytest.approx(4.0) and by.loc[26, "mass"] == pytest.approx(4.0)
    assert by["share"].sum() == pytest.approx(1.0) and by.loc[7, "share"] == pytest.approx(0.5)
    assert by.loc[26, "area_share"] == pytest.approx(0.5) and by.loc[26, "density"] == pytest.approx(1.0)
    moving = moving_share(_result([prev], [cur]), lambda f, size: labels == 26)
    assert moving.loc[0, "moving_share"] == pytest.approx(0.5) and moving.loc[0, "moving_area"] == pytest.approx(0.5)
    s = moving_summary(moving)
    assert s.loc[0, "share_to_area_ratio"] == pytest.approx(1.0)


@pytest.fixture()
def kitti_masks(kitti_mini, tmp_path):
    """Label-id masks for kitti_mini frames 0..15: road below the horizon, a 'car' box, sky, building."""
    folder = tmp_path / "masks"
    folder.mkdir()
    h, w = 370, 1226
    for f in range(16):
        m = np.full((h, w), 11, np.uint8)  # building
        m[:120] = 23  # sky
        m[220:] = 7  # road
        m[200:300, 400 + 10 * f:600 + 10 * f] = 26  # a car moving right
        cv2.imwrite(str(folder / f"{f:06d}.png"), m)
    return folder


def _cli(*args):
    return main([str(a) for a in args])


def test_consistency_cli_on_kitti_mini_with_masks(tiny_checkpoints, kitti_mini, kitti_masks, tmp_path, capsys):
    out = tmp_path / "cons"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = _cli("consistency", "--seg-masks", kitti_masks, "--seq", "06", "--frames", "5:15", "--kitti-root", kitti_mini,
              "--models", models, "--steps", "8", "--no-cache", "--out", out)
    assert rc == 0, capsys.readouterr().err
    table = pd.read_csv(out / "consistency.csv")
    assert list(table.columns) == ["model", "frame", "category", "mass", "share", "area_share", "density"]
    sums = table.groupby(["model", "frame"])["share"].sum()
    assert np.allclose(sums, 1.0) and len(sums) == 20
    assert set(table["category"]) == {"building", "sky", "road", "car"}
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary.columns) >= {"model", "switches", "dominant", "dominant_share", "entropy_bits"}
    top = pd.read_csv(out / "top.csv")
    assert len(top) == 20 and set(top["category"]) <= {"building", "sky", "road", "car"}
    mv = pd.read_csv(out / "moving_share_summary.csv")
    assert len(mv) == 2 and (mv["frames_with_moving_objects"] == 10).all()
    m = json.loads((out / "manifest.json").read_text())
    assert "car" in m["moving_origin"] and m["kind"] == "consistency"
    assert "timeline" in (out / "report.html").read_text()


def test_consistency_bad_masks(tiny_checkpoints, kitti_mini, kitti_masks, tmp_path, capsys):
    base = ["consistency", "--seq", "06", "--kitti-root", kitti_mini, "--models", tiny_checkpoints["avo"],
            "--steps", "4", "--no-cache"]
    # frames without masks: named in the error
    for f in (12, 13, 14):
        (kitti_masks / f"{f:06d}.png").unlink()
    assert _cli(*base, "--seg-masks", kitti_masks, "--frames", "10:15", "--out", tmp_path / "a") == 1
    err = capsys.readouterr().err
    assert "000012-000014" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "a").exists()
    # unknown label values: reported by value
    bad = kitti_masks / "000006.png"
    m = cv2.imread(str(bad), cv2.IMREAD_UNCHANGED)
    m[0, 0] = 200
    cv2.imwrite(str(bad), m)
    assert _cli(*base, "--seg-masks", kitti_masks, "--frames", "6:8", "--out", tmp_path / "b") == 1
    assert "[200]" in capsys.readouterr().err and not (tmp_path / "b").exists()


def test_masks_of_another_size_are_resized_and_said_so(tiny_checkpoints, kitti_mini, kitti_masks, tmp_path, capsys):
    small = tmp_path / "small"
    small.mkdir()
    for p in sorted(kitti_masks.glob("*.png"))[:6]:
        m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(small / p.name), cv2.resize(m, (613, 185), interpolation=cv2.INTER_NEAREST))
    rc = _cli("consistency", "--seg-masks", small, "--seq", "06", "--frames", "2:5", "--kitti-root", kitti_mini,
              "--models", tiny_checkpoints["deepvo"], "--steps", "4", "--no-cache", "--out", tmp_path / "c")
    assert rc == 0
    assert "resized with nearest neighbour" in capsys.readouterr().out
    assert "resized with nearest neighbour" in json.dumps(json.loads((tmp_path / "c" / "manifest.json").read_text()))


def test_loss_cli_and_report_assembly(tiny_checkpoints, kitti_mini, kitti_masks, tmp_path, capsys):
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    out = tmp_path / "loss"
    assert _cli("loss", "--seq", "06", "--frames", "3:16", "--kitti-root", kitti_mini, "--models", models,
                "--seg-masks", kitti_masks, "--out", out) == 0
    loss = pd.read_csv(out / "loss.csv")
    axes = ["loss_x", "loss_y", "loss_z", "loss_rx", "loss_ry", "loss_rz"]
    assert list(loss.columns) == ["model", "frame", "loss", "t_err", "r_err", *axes] and len(loss) == 26
    assert np.allclose(loss[axes].sum(axis=1), loss["loss"], rtol=1e-9, atol=1e-12)  # the axes split the loss
    assert (loss["loss"] >= 0).all() and loss["t_err"].between(0, 5).all()
    area = pd.read_csv(out / "moving_area.csv")
    assert area["moving_area"].between(0.04, 0.06).all()  # the 100x200 'car' of 370x1226
    fl = pd.read_csv(out / "fluctuation.csv")
    assert set(fl.columns) >= {"model", "mean_loss", "std_loss", "max_jump", "share_ry"}
    shares = fl[[f"share_{a.removeprefix('loss_')}" for a in axes]]
    assert np.allclose(shares.sum(axis=1), 1.0)
    first = loss[loss["model"] == loss["model"].iloc[0]]
    assert fl["share_z"].iloc[0] == pytest.approx(first["loss_z"].sum() / first["loss"].sum())
    assert (out / "loss_trace.png").is_file()
    sal = tmp_path / "sal"
    assert _cli("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models", models,
                "--steps", "4", "--no-cache", "--out", sal) == 0
    capsys.readouterr()
    assert _cli("report", "--from", out, sal, "--out", tmp_path / "r.html") == 0
    html = (tmp_path / "r.html").read_text()
    # every section of each part: the saliency run's frame viewer and animation included
    assert "Loss trace" in html and "Saliency" in html and "image/gif" in html
    assert 'id="frame-viewer-2"' in html and "data-frame-viewer" in html
    assert _cli("report", "--from", out, "--from", sal, "--out", tmp_path / "png", "--format", "png") == 0
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert [p.name for p in pngs] == ["01_loss_loss_trace.png", "02_saliency_saliency_panels.png"]
    img = cv2.imread(str(pngs[0]))
    assert img.shape[1] > 2000  # 300 dpi
    # a folder that is not a result folder: one line, nothing written
    assert _cli("report", "--from", kitti_mini, "--out", tmp_path / "x.html") == 1
    assert "not an avo-xai result folder" in capsys.readouterr().err and not (tmp_path / "x.html").exists()


def test_saliency_on_builtin_data_with_moving_share(tiny_checkpoints, tmp_path, capsys):
    """The built-in data: no --kitti-root, said so; moving-object share from ground truth."""
    out = tmp_path / "b"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = _cli("saliency", "--seq", "07", "--frames", "100:103", "--models", models, "--steps", "4", "--out", out)
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "built-in synthetic data" in cap.err
    assert "attribution on moving objects" in cap.out
    mv = pd.read_csv(out / "moving_share.csv")
    assert len(mv) == 6 and mv["moving_area"].between(0, 1).all()
    assert json.loads((out / "manifest.json").read_text())["moving_origin"] == "ground-truth moving-object masks"


def test_timeline_legend_has_one_entry_per_category():
    from avo_xai.viz.plots import timeline_figure

    top = pd.DataFrame({"model": ["avo"] * 6 + ["deepvo"] * 6, "frame": list(range(6)) * 2,
                        "category": ["building", "sky", "building", "building", "road", "sky",
                                     "sky", "sky", "car", "building", "building", "car"]})
    colors = {"building": (70, 70, 70), "sky": (70, 130, 180), "road": (128, 64, 128), "car": (0, 0, 142)}
    fig = timeline_figure(top, colors)
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["building", "sky", "road", "car"]
    # the strip of each model shows its top category per frame in the palette colour
    strip = fig.axes[0].get_images()[0].get_array()
    assert np.allclose(strip[0, 1], np.array(colors["sky"]) / 255.0)
