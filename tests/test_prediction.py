"""The prediction beside its explanation: per-frame estimate against ground truth, summary,
out-of-distribution banner, captions and the error timeline."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from avo_xai.evaluation.prediction import (
    out_of_distribution,
    panel_caption,
    predict_frames,
    prediction_summary,
    prediction_table,
    yaw_deg,
)
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.poses import write_pose_file
from avo_xai.geometry import se3_log
from avo_xai.models.protocol import ModelCard


def _turn_poses(n: int, radius: float = 20.0, step: float = 1.0, right: bool = True) -> np.ndarray:
    """Camera-to-world poses of a drive along a circle in the x-z plane (y down), built from the
    positions: the optical axis (z) is the direction of travel, y points down."""
    sign = 1.0 if right else -1.0
    theta = np.arange(n) * step / radius
    pos = np.stack([sign * radius * (1 - np.cos(theta)), np.zeros(n), radius * np.sin(theta)], axis=1)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    for k in range(n):
        z = np.array([sign * np.sin(theta[k]), 0.0, np.cos(theta[k])])
        y = np.array([0.0, 1.0, 0.0])
        poses[k, :3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
        poses[k, :3, 3] = pos[k]
    return poses


def _kitti_root(root: Path, poses: np.ndarray | None, n: int, seq: str = "00") -> Path:
    """A tiny KITTI-layout root: n gray-noise frames of 32x96 and the given poses."""
    img_dir = root / "sequences" / seq / "image_2"
    img_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        cv2.imwrite(str(img_dir / f"{k:06d}.png"), rng.integers(0, 200, (32, 96, 3), dtype=np.uint8))
    if poses is not None:
        (root / "poses").mkdir()
        write_pose_file(root / "poses" / f"{seq}.txt", poses)
    return root


@pytest.fixture
def turn(tmp_path):
    poses = _turn_poses(8)
    return KittiOdometry(_kitti_root(tmp_path, poses, 8)).sequence("00"), poses


def test_exact_estimate_has_zero_error_and_true_speed(turn):
    seq, poses = turn
    rel = np.linalg.solve(poses[:-1], poses[1:])
    xi = {t: se3_log(rel[t - 1]) for t in range(1, 8)}
    tab = prediction_table(xi, seq, range(1, 8), "exact")
    assert list(tab["frame"]) == list(range(1, 8))
    np.testing.assert_allclose(tab["gt_speed_m"], np.linalg.norm(rel[:, :3, 3], axis=1), atol=1e-12)
    np.testing.assert_allclose(tab["est_speed_m"], tab["gt_speed_m"], atol=1e-9)
    for col in ("speed_error_m", "yaw_error_deg", "trans_error_m", "rot_error_deg"):
        assert tab[col].abs().max() < 1e-6, col
    # a chord of 1 m of arc: slightly below 1 m
    assert tab["gt_speed_m"].between(0.99, 1.0).all()


def test_scaled_translation_gives_known_speed_ratio(turn):
    seq, poses = turn
    rel = np.linalg.solve(poses[:-1], poses[1:])
    xi = {t: se3_log(rel[t - 1]) * np.array([0.5, 0.5, 0.5, 1, 1, 1]) for t in range(1, 8)}
    tab = prediction_table(xi, seq, range(1, 8), "half")
    np.testing.assert_allclose(tab["est_speed_m"] / tab["gt_speed_m"], 0.5, rtol=1e-9)
    np.testing.assert_allclose(tab["speed_error_m"], -0.5 * tab["gt_speed_m"], rtol=1e-9)
    assert tab["rot_error_deg"].max() < 1e-6
    s = prediction_summary(tab).iloc[0]
    assert s["speed_ratio"] == pytest.approx(0.5, rel=1e-9)
    assert s["frames_with_ground_truth"] == 7


@pytest.mark.parametrize("right", [True, False])
def test_yaw_sign_follows_the_direction_of_travel(tmp_path, right):
    """Positive yaw is a right turn: the heading of the displacement (atan2(dx, dz), from the
    positions alone) changes the same way as the estimated rotation's yaw."""
    poses = _turn_poses(6, right=right)
    seq = KittiOdometry(_kitti_root(tmp_path, poses, 6)).sequence("00")
    tab = prediction_table({t: np.zeros(6) for t in range(1, 6)}, seq, range(1, 6), "still")
    d = np.diff(poses[:, :3, 3], axis=0)
    heading = np.degrees(np.arctan2(d[:, 0], d[:, 2]))
    np.testing.assert_allclose(tab["gt_yaw_rate_deg"].to_numpy()[1:], np.diff(heading), atol=1e-9)
    assert (np.sign(tab["gt_yaw_rate_deg"]) == (1 if right else -1)).all()
    # 1 m of arc on a 20 m radius turns 1/20 rad a frame
    np.testing.assert_allclose(tab["gt_yaw_rate_deg"].abs(), np.degrees(1 / 20), rtol=1e-9)
    # a zero estimate: the error is minus the truth
    np.testing.assert_allclose(tab["yaw_error_deg"], -tab["gt_yaw_rate_deg"], atol=1e-12)


def test_no_ground_truth_gives_estimates_only(tmp_path):
    seq = KittiOdometry(_kitti_root(tmp_path, None, 4)).sequence("00")
    xi = {t: np.array([0, 0, 0.8, 0, 0.01, 0]) for t in range(1, 4)}
    tab = prediction_table(xi, seq, range(1, 4), "m")
    assert tab["est_speed_m"].gt(0.79).all() and tab["est_yaw_rate_deg"].gt(0).all()
    assert tab[["gt_speed_m", "speed_error_m", "trans_error_m", "rot_error_deg"]].isna().all().all()
    assert np.isnan(prediction_summary(tab).iloc[0]["speed_ratio"])
    assert panel_caption(tab.iloc[0]).endswith("| no ground truth")
    with pytest.raises(Exception, match="frame 0"):
        prediction_table(xi, seq, range(0, 3), "m")


def test_context_rows_line_up_with_the_integrated_trajectory(tiny_checkpoints, kitti_mini):
    """xi_at(t) of the context is the pair (t-1, t): its speed is the step of the trajectory
    that evaluation integrates from the same model."""
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.predict import predict_sequence
    from avo_xai.models.registry import load_model

    model, ckpt = load_model(str(tiny_checkpoints["avo"]), "cpu")
    seq = KittiOdometry(kitti_mini).sequence("06")
    tab = predict_frames({"avo": (model, ckpt)}, seq, range(1, 6))
    pred = predict_sequence(model, FrameStack.load(seq, range(0, 6), tuple(ckpt.input_size), False), progress=False)
    steps = np.linalg.norm(np.diff(pred.poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(tab["est_speed_m"], steps, rtol=1e-4)
    assert tab["gt_speed_m"].notna().all()


class _Ckpt:
    def __init__(self, data):
        self.provenance = {"data": data}
        self.arch = "avo"


def _table(ratio: float, model: str = "avo") -> pd.DataFrame:
    return pd.DataFrame({"model": model, "frame": [1, 2], "est_speed_m": [ratio * 1.0, ratio * 1.2],
                         "gt_speed_m": [1.0, 1.2], "speed_error_m": [0.0, 0.0], "est_yaw_rate_deg": 0.0,
                         "gt_yaw_rate_deg": 0.0, "yaw_error_deg": 0.0, "trans_error_m": 0.0, "rot_error_deg": 0.0})


def test_out_of_distribution_banner():
    ck = _Ckpt("built-in synthetic data (seeds 2026, 2027, 2028)")
    # the built-in world under another seed is the data it was trained on
    assert out_of_distribution(ck, "built-in synthetic data (seed 2026)", _table(0.5)) is None
    banner = out_of_distribution(ck, "KITTI odometry at /data/kitti", _table(0.56))
    assert "avo was trained on built-in synthetic data" in banner
    assert "0.62 m a frame where the truth is 1.10 m (x0.56)" in banner and "wrong poses" in banner
    assert "cannot be checked" in out_of_distribution(ck, "KITTI odometry at /data/kitti")
    near = out_of_distribution(ck, "KITTI odometry at /data/kitti", _table(0.95))
    assert "x0.95" in near and "explain wrong poses" not in near
    # several models: the named one's numbers
    both = pd.concat([_table(0.5), _table(0.9, "deepvo")])
    assert "x0.90" in out_of_distribution(ck, "KITTI odometry at /k", both, name="deepvo")


def test_unknown_training_data_gets_a_note_only_when_the_speed_is_off():
    card = ModelCard(kind="python", arch="mine", path=None, sha256=None, input_size=(32, 96),
                     provenance={"file": "mine.py"})
    assert out_of_distribution(card, "KITTI odometry at /k", _table(1.1)) is None
    assert out_of_distribution(card, "KITTI odometry at /k") is None
    note = out_of_distribution(card, "KITTI odometry at /k", _table(0.5, "python:mine"))
    assert "python:mine's training data is unknown" in note and "x0.50" in note


def test_panel_caption():
    row = {"est_speed_m": 0.581, "est_yaw_rate_deg": 0.31, "gt_speed_m": 1.04, "gt_yaw_rate_deg": 0.1,
           "speed_error_m": -0.459, "yaw_error_deg": 0.21}
    assert panel_caption(row) == "est 0.58 m, +0.3 deg | gt 1.04 m, +0.1 deg | err -0.46 m, +0.2 deg"


def test_error_timeline_panels():
    from avo_xai.viz.prediction_plot import error_timeline

    tab = pd.concat([_table(0.5), _table(0.9, "deepvo")])
    fig = error_timeline(tab)
    assert len(fig.axes) == 3
    assert len(fig.axes[0].lines) == 3  # two estimates and the ground truth
    stats = pd.DataFrame({"model": ["avo", "avo", "deepvo", "deepvo"], "frame": [1, 2, 1, 2],
                          "completeness": [0.01, 0.02, 0.03, 0.04], "steps": [50] * 4})
    fig = error_timeline(tab, stats, stat="completeness", marks=[2])
    assert len(fig.axes) == 4 and fig.axes[3].get_ylabel() == "completeness"
    np.testing.assert_allclose(fig.axes[3].lines[1].get_ydata(), [0.03, 0.04])
    with pytest.raises(ValueError, match="stat="):
        error_timeline(tab, stats.drop(columns="completeness").assign(other=1.0))
    # one statistic among several that it prefers: picked without being named
    assert error_timeline(tab, stats).axes[3].get_ylabel() == "completeness"
    no_gt = tab.assign(gt_speed_m=np.nan, speed_error_m=np.nan, yaw_error_deg=np.nan)
    assert len(error_timeline(no_gt).axes[0].lines) == 2


def test_yaw_of_a_pure_rotation_about_y():
    c, s = np.cos(0.1), np.sin(0.1)
    assert yaw_deg(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])) == pytest.approx(np.degrees(0.1))
