"""The paper's scenarios: the finder on a synthetic drive with a known turn, a bright frame and
known moving-object areas, and ``avo-xai scenarios`` end to end on a tiny KITTI-layout root."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from avo_xai.analyses.scenarios import SCENARIOS, find_scenarios
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.poses import write_pose_file

N = 60
H, W = 32, 96


def _poses(yaw_rate_deg: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Poses whose relative motion into frame t turns by yaw_rate_deg[t] about the camera's y
    axis and moves speed[t] along its new optical axis (index 0 unused)."""
    poses = np.repeat(np.eye(4)[None], len(speed), axis=0)
    theta = 0.0
    for t in range(1, len(speed)):
        theta += np.radians(yaw_rate_deg[t])
        c, s = np.cos(theta), np.sin(theta)
        poses[t, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        poses[t, :3, 3] = poses[t - 1, :3, 3] + speed[t] * np.array([s, 0.0, c])
    return poses


def _drive(turn_at: int = 40, turn_deg: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(N)
    yaw = turn_deg * np.exp(-(((t - turn_at) / 4.0) ** 2))
    yaw += -1.0 * np.exp(-(((t - 10) / 2.0) ** 2))  # a smaller left turn early on
    speed = np.where(t < 8, 0.2, 1.0)
    return yaw, speed


def _root(tmp_path: Path, poses: np.ndarray | None, bright: dict[int, float] | None = None,
          moving: dict[int, float] | None = None) -> Path:
    """A KITTI-layout root of N noise frames (gray below 200); ``bright``: frame -> share of
    pixels set to 255; ``moving``: frame -> area share of the moving-object mask (written with
    road semantics, as the built-in data has them)."""
    root = tmp_path / "kitti"
    seq = root / "sequences" / "00"
    rng = np.random.default_rng(1)
    for sub in ("image_2",) + (("semantic", "dynamic") if moving is not None else ()):
        (seq / sub).mkdir(parents=True)
    for k in range(N):
        img = rng.integers(0, 200, (H, W, 3), dtype=np.uint8)
        share = (bright or {}).get(k, 0.0)
        if share:
            img[: int(round(share * H))] = 255
        cv2.imwrite(str(seq / "image_2" / f"{k:06d}.png"), img)
        if moving is not None:
            cv2.imwrite(str(seq / "semantic" / f"{k:06d}.png"), np.full((H, W), 7, np.uint8))
            m = np.zeros((H, W), np.uint8)
            m[:, : int(round(moving.get(k, 0.0) * W))] = 1
            cv2.imwrite(str(seq / "dynamic" / f"{k:06d}.png"), m)
    if poses is not None:
        (root / "poses").mkdir()
        write_pose_file(root / "poses" / "00.txt", poses)
    return root


def _mask_fn(areas: dict[int, float]):
    def moving(frame: int, size: tuple[int, int]) -> np.ndarray:
        h, w = size
        m = np.zeros((h, w), bool)
        m[:, : int(round(areas.get(frame, 0.0) * w))] = True
        return m

    return moving


def _by_kind(found):
    assert [s.kind for s in found] == list(SCENARIOS)
    return {s.kind: s for s in found}


@pytest.mark.parametrize("turn_at, turn_deg", [(40, 4.0), (25, -6.0)])
def test_turning_is_the_frame_of_largest_yaw_rate(tmp_path, turn_at, turn_deg):
    yaw, speed = _drive(turn_at, turn_deg)
    seq = KittiOdometry(_root(tmp_path, _poses(yaw, speed))).sequence("00")
    s = _by_kind(find_scenarios(seq, moving=None, min_gap=10))
    assert s["turning"].frame == turn_at == int(np.argmax(np.abs(yaw)))
    assert s["turning"].score == pytest.approx(turn_deg, abs=1e-6)
    assert ("right turn" if turn_deg > 0 else "left turn") in s["turning"].reason
    # straight: fast, and no turning in the window around it
    st = s["straight"]
    assert st.found and speed[st.frame] == 1.0
    window = np.abs(yaw[max(0, st.frame - 5): st.frame + 6])
    assert st.score == pytest.approx(window.max(), abs=1e-6) and st.score < 0.05
    # no masks: the three moving kinds are missing, with the reason
    assert all(not s[k].found and "no moving-object masks" in s[k].reason for k in ("moving_1", "moving_2", "moving_3"))


def test_saturation_picks_the_bright_frame_also_when_sampled(tmp_path):
    yaw, speed = _drive()
    seq = KittiOdometry(_root(tmp_path, _poses(yaw, speed), bright={11: 0.1, 12: 0.4, 13: 0.1})).sequence("00")
    for stride in (1, 5):  # frame 12 is not among the samples 1, 6, 11, ...: found by the refinement
        s = _by_kind(find_scenarios(seq, moving=None, min_gap=10, stride=stride))["saturation"]
        assert s.frame == 12 and s.score == pytest.approx(round(0.4 * H) / H)


def test_moving_objects_are_spread_apart_and_missing_ones_said(tmp_path):
    yaw, speed = _drive()
    seq = KittiOdometry(_root(tmp_path, _poses(yaw, speed), bright={12: 0.4})).sequence("00")
    areas = {30: 0.3, 32: 0.29, 55: 0.2, 5: 0.1, 45: 0.8, 2: 0.25}
    found = find_scenarios(seq, moving=_mask_fn(areas), min_gap=8)
    s = _by_kind(found)
    # 32 is within the gap of 30; 45 is nearly all moving object; 5 is within the gap of the bright frame 12;
    # at 2 the ego car crawls (0.2 m/frame against 1.0)
    assert (s["moving_1"].frame, s["moving_2"].frame) == (30, 55)
    assert not s["moving_3"].found and "no further frame" in s["moving_3"].reason
    chosen = [x.frame for x in found if x.found]
    assert len(chosen) == 5 and all(abs(a - b) >= 8 for i, a in enumerate(chosen) for b in chosen[i + 1:])


def test_without_ground_truth_or_saturation_kinds_are_missing(tmp_path):
    seq = KittiOdometry(_root(tmp_path, None)).sequence("00")
    s = _by_kind(find_scenarios(seq, moving=None))
    assert not any(x.found for x in s.values())
    assert "no ground truth" in s["turning"].reason and "no ground truth" in s["straight"].reason
    assert "no frame with 2% of its pixels near saturation" in s["saturation"].reason


def _cli(*args) -> int:
    return main([str(a) for a in args])


def test_scenarios_cli_end_to_end(tiny_checkpoints, tmp_path, capsys):
    yaw, speed = _drive()
    areas = {30: 0.3, 55: 0.2, 20: 0.15}
    root = _root(tmp_path, _poses(yaw, speed), bright={12: 0.4}, moving=areas)
    out = tmp_path / "scen"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = _cli("scenarios", "--seq", "00", "--kitti-root", root, "--models", models, "--steps", "4",
              "--min-gap", "8", "--no-cache", "--out", out)
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    table = pd.read_csv(out / "scenarios.csv")
    assert list(table["kind"]) == list(SCENARIOS)
    got = dict(zip(table["kind"], table["frame"]))
    assert got["turning"] == 40 and got["saturation"] == 12
    assert {got["moving_1"], got["moving_2"], got["moving_3"]} == {30, 55, 20}
    # each row carries each model's error at that frame, the same as in the per-frame table
    pred = pd.read_csv(out / "predictions.csv")
    name = sorted(pred["model"].unique())[0]
    p = pred[(pred["model"] == name) & (pred["frame"] == 40)].iloc[0]
    row = table[table["kind"] == "turning"].iloc[0]
    assert row[f"{name}_speed_error_m"] == pytest.approx(p["speed_error_m"])
    assert p["gt_yaw_rate_deg"] == pytest.approx(yaw[40])
    png = cv2.imread(str(out / "scenarios.png"))
    assert png is not None and png.shape[1] > 4000  # six columns at 300 dpi
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == "scenarios" and len(manifest["scenarios"]) == 6
    html = (out / "report.html").read_text()
    assert "Scenarios: sequence 00" in html and "data:image/png;base64" in html
    assert "Turning: frame 40" in cap.out and "wrote" in cap.out
    # trained elsewhere (the test models say "untrained test model"): the banner says so
    assert "was trained on untrained test model only" in cap.err
    from avo_xai.results import result_kind

    assert result_kind(out) == "scenarios"  # so that a later run may replace it


def test_scenarios_cli_nothing_found_is_one_line_and_no_folder(tiny_checkpoints, tmp_path, capsys):
    root = _root(tmp_path, None)
    out = tmp_path / "none"
    rc = _cli("scenarios", "--seq", "00", "--kitti-root", root, "--models", str(tiny_checkpoints["avo"]),
              "--steps", "4", "--out", out)
    err = capsys.readouterr().err
    assert rc == 1 and "no scenario was found in sequence 00" in err and not out.exists()
    assert len([ln for ln in err.splitlines() if ln.startswith("avo-xai: error")]) == 1
