"""Odometry metrics: KITTI segment metric, alignment, ATE, RPE, the CLI.

Independent references: evo's published APE statistics (its result archives in the shared data),
closed-form answers on constructed trajectories, and a plain-loop re-computation of the KITTI
segment metric written from the devkit's / kitti-odom-eval's description.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest

from avo_xai.data.poses import read_pose_file, write_pose_file
from avo_xai.errors import DataError
from avo_xai.evaluation import (
    KITTI_LENGTHS,
    align_trajectory,
    evaluate_odometry,
    evaluate_pose_files,
    segment_errors,
    umeyama,
)

DEG = 180.0 / math.pi


# --------------------------------------------------------------------------- helpers


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula (written here so that the tests do not lean on the code under test)."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def straight_line(n: int, spacing: float = 1.0) -> np.ndarray:
    """n identity-orientation poses along +z (KITTI's forward axis), ``spacing`` metres apart."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = spacing * np.arange(n)
    return poses


def perturbed_copy(gt: np.ndarray, seed: int = 7) -> np.ndarray:
    """Re-integrate gt's frame steps with noisy translation scale and small random rotations."""
    rng = np.random.default_rng(seed)
    out = [gt[0].copy()]
    for k in range(len(gt) - 1):
        step = np.linalg.inv(gt[k]) @ gt[k + 1]
        noise = np.eye(4)
        noise[:3, :3] = rotation_about(rng.normal(size=3), 2e-4 * (0.5 + abs(rng.normal())))
        step[:3, 3] *= 1.0 + 0.02 * rng.normal()
        out.append(out[-1] @ step @ noise)
    return np.stack(out)


def similarity_moved(poses: np.ndarray, scale: float, rotation: np.ndarray,
                     translation: np.ndarray) -> np.ndarray:
    """poses seen in another world frame and unit: p -> s R p + t, R_k -> R R_k."""
    out = poses.copy()
    out[:, :3, 3] = scale * poses[:, :3, 3] @ rotation.T + translation
    out[:, :3, :3] = rotation @ poses[:, :3, :3]
    return out


def displacement_ratios(gt: np.ndarray, segments) -> list[float]:
    """|inv(A) t| / L of each segment's ground-truth motion [A | t]: for an estimate whose
    positions are scaled by s (rotations kept), E = [I | (1 - s) inv(A) t]."""
    ratios = []
    for seg in segments:
        motion = np.linalg.inv(gt[seg.first_frame]) @ gt[seg.last_frame]
        ratios.append(float(np.linalg.norm(np.linalg.solve(motion[:3, :3], motion[:3, 3])))
                      / seg.length_m)
    return ratios


def evo_rmse(real_data: Path, archive: str) -> float:
    with zipfile.ZipFile(real_data / "evo_kitti00" / "res_files" / archive) as zf:
        info = json.loads(zf.read("info.json"))
        assert "SE(3) Umeyama alignment" in info["title"]
        return float(json.loads(zf.read("stats.json"))["rmse"])


def reference_kitti(gt: np.ndarray, est: np.ndarray, align: str):
    """kitti-odom-eval's procedure, plain loops: first-frame re-expression, optional LSQ scale,
    path distances, the strict '>' end-frame rule, start frames every 10, E = inv(dP) dG,
    clipped-arccos angle; returns (segments, ATE, RPE trans, RPE rot deg)."""
    n = len(gt)
    g0_inv = np.linalg.inv(gt[0])
    p0_inv = np.linalg.inv(est[0])
    G = [g0_inv @ gt[k] for k in range(n)]
    P = [p0_inv @ est[k] for k in range(n)]
    if align == "scale":
        num = sum(float(np.dot(P[k][:3, 3], G[k][:3, 3])) for k in range(n))
        den = sum(float(np.dot(P[k][:3, 3], P[k][:3, 3])) for k in range(n))
        for k in range(n):
            P[k] = P[k].copy()
            P[k][:3, 3] *= num / den
    dist = [0.0]
    for k in range(1, n):
        d = [G[k][i, 3] - G[k - 1][i, 3] for i in range(3)]
        dist.append(dist[-1] + math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2))
    segments = []
    for first in range(0, n, 10):
        for length in (100, 200, 300, 400, 500, 600, 700, 800):
            last = -1
            for i in range(first, n):
                if dist[i] > dist[first] + length:
                    last = i
                    break
            if last == -1:
                continue
            delta_gt = np.linalg.inv(G[first]) @ G[last]
            delta_est = np.linalg.inv(P[first]) @ P[last]
            e = np.linalg.inv(delta_est) @ delta_gt
            t = math.sqrt(e[0, 3] ** 2 + e[1, 3] ** 2 + e[2, 3] ** 2)
            r = math.acos(max(min(0.5 * (e[0, 0] + e[1, 1] + e[2, 2] - 1.0), 1.0), -1.0))
            segments.append((first, last, float(length), t / length, r / length))
    ate = math.sqrt(sum(float(np.sum((G[k][:3, 3] - P[k][:3, 3]) ** 2)) for k in range(n)) / n)
    rpe_t, rpe_r = [], []
    for k in range(n - 1):
        e = np.linalg.inv(np.linalg.inv(G[k]) @ G[k + 1]) @ (np.linalg.inv(P[k]) @ P[k + 1])
        rpe_t.append(float(np.linalg.norm(e[:3, 3])))
        rpe_r.append(math.acos(max(min(0.5 * (np.trace(e[:3, :3]) - 1.0), 1.0), -1.0)))
    return segments, ate, sum(rpe_t) / len(rpe_t), DEG * sum(rpe_r) / len(rpe_r)


@pytest.fixture(scope="module")
def gt07(real_data: Path) -> np.ndarray:
    return read_pose_file(real_data / "kitti_gt_poses" / "07.txt").poses


@pytest.fixture(scope="module")
def est07(gt07: np.ndarray) -> np.ndarray:
    return perturbed_copy(gt07)


# --------------------------------------------------------------------------- Umeyama


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3)) * [30.0, 2.0, 80.0]
    rotation = rotation_about([0.3, -1.0, 0.2], 0.7)
    dst = 2.5 * src @ rotation.T + [10.0, -3.0, 4.0]
    r, t, s = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(r, rotation, atol=1e-12)
    np.testing.assert_allclose(t, [10.0, -3.0, 4.0], atol=1e-10)
    assert s == pytest.approx(2.5, rel=1e-12)
    fit = umeyama(src, dst, with_scale=False)
    assert fit.scale == 1.0
    np.testing.assert_allclose(fit.rotation, rotation, atol=1e-12)  # scale does not tilt R


def test_umeyama_gives_a_proper_rotation_for_mirrored_points():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    mirrored = src * [-1.0, 1.0, 1.0]
    r, _, _ = umeyama(src, mirrored, with_scale=False)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)


# --------------------------------------------------------------------------- evo reference


@pytest.mark.parametrize("name, archive, published", [
    ("KITTI_00_ORB.txt", "orb_ape.zip", 1.3034497),
    ("KITTI_00_SPTAM.txt", "sptam_ape.zip", 3.7384879),
])
def test_ate_with_6dof_alignment_equals_evo_ape(real_data, name, archive, published):
    result = evaluate_pose_files(real_data / "kitti_gt_poses" / "00.txt",
                                 real_data / "evo_kitti00" / name, align="6dof")
    assert result.ate_rmse_m == pytest.approx(evo_rmse(real_data, archive), rel=1e-9)
    assert result.ate_rmse_m == pytest.approx(published, abs=1e-7)
    assert result.n_frames == 4541 and result.alignment == "6dof"
    # A rigid alignment moves the whole trajectory: the segment metric is unchanged by it.
    plain = evaluate_pose_files(real_data / "kitti_gt_poses" / "00.txt",
                                real_data / "evo_kitti00" / name, align="none")
    assert result.t_rel_percent == pytest.approx(plain.t_rel_percent, rel=1e-9)
    assert result.r_rel_deg_per_100m == pytest.approx(plain.r_rel_deg_per_100m, rel=1e-9)
    assert plain.ate_rmse_m > 2 * result.ate_rmse_m  # first-frame alignment only: larger ATE


# --------------------------------------------------------------------------- known answers


@pytest.mark.parametrize("align", ["none", "scale", "6dof", "7dof"])
def test_ground_truth_against_itself_gives_zeros(gt07, align):
    m = evaluate_odometry(gt07, gt07, align=align)
    assert m.n_segments > 300  # KITTI 07 is 695 m long: no 700 or 800 m segment
    assert abs(m.t_rel_percent) < 1e-9
    assert abs(m.ate_rmse_m) < 1e-9
    assert abs(m.rpe_trans_m) < 1e-9
    # arccos(1 - eps) ~ sqrt(2 eps): float64 round-off in E leaves ~1e-8 rad, as in the devkit.
    assert abs(m.r_rel_deg_per_100m) < 1e-5
    assert abs(m.rpe_rot_deg) < 1e-5
    assert [b.n_segments > 0 for b in m.per_length] == [True] * 6 + [False] * 2
    for b in m.per_length[:6]:
        assert abs(b.t_rel_percent) < 1e-9 and abs(b.r_rel_deg_per_100m) < 1e-5


def expected_segments(n_frames: int, lengths=KITTI_LENGTHS):
    """Segments of a 1 m-spaced straight line: the end frame is first + L + 1 (strict '>')."""
    return [(f, f + int(L) + 1, L) for f in range(0, n_frames, 10) for L in lengths
            if f + int(L) + 1 <= n_frames - 1]


def test_increments_scaled_by_1_1_on_a_straight_line():
    gt = straight_line(1001)
    est = straight_line(1001, spacing=1.1)
    m = evaluate_odometry(gt, est, align="none")
    segs = expected_segments(1001)
    # |t_E| = 0.1 x driven distance (L + 1 m), divided by the nominal L: 10 % x (L+1)/L.
    expected_t = 100.0 * np.mean([0.1 * (L + 1) / L for _, _, L in segs])
    assert m.n_segments == len(segs)
    assert [(s.first_frame, s.last_frame, s.length_m) for s in m.segments] == segs
    assert m.t_rel_percent == pytest.approx(expected_t, rel=1e-12)
    assert 10.0 < m.t_rel_percent < 10.0 * 1.011
    for s in m.segments:
        assert s.t_err == pytest.approx(0.1 * (s.length_m + 1) / s.length_m, rel=1e-12)
    assert m.r_rel_deg_per_100m == 0.0 and m.rpe_rot_deg == 0.0
    assert m.rpe_trans_m == pytest.approx(0.1, rel=1e-12)
    k = np.arange(1001)
    assert m.ate_rmse_m == pytest.approx(0.1 * math.sqrt(np.mean(k * k)), rel=1e-12)
    # The least-squares scale undoes a global scale exactly.
    fixed = evaluate_odometry(gt, est, align="scale")
    assert fixed.t_rel_percent < 1e-10 and fixed.ate_rmse_m < 1e-9


def test_constant_yaw_offset_per_frame_gives_the_expected_r_rel():
    eps = 1e-3
    gt = straight_line(1001)
    est = gt.copy()
    for k in range(len(est)):
        est[k, :3, :3] = rotation_about([0.0, 1.0, 0.0], k * eps)  # yaw: about the camera y axis
    m = evaluate_odometry(gt, est, align="none")
    segs = expected_segments(1001)
    expected_r = 100.0 * DEG * np.mean([(last - first) * eps / L for first, last, L in segs])
    assert m.r_rel_deg_per_100m == pytest.approx(expected_r, rel=1e-9)
    assert m.r_rel_deg_per_m == pytest.approx(expected_r / 100.0, rel=1e-9)
    assert m.rpe_rot_deg == pytest.approx(eps * DEG, rel=1e-7)
    assert m.ate_rmse_m < 1e-12  # positions are untouched ...
    # ... but each 1 m step, seen from the turned frame k, is off by 2 sin(k eps / 2) metres.
    steps = [2.0 * math.sin(k * eps / 2.0) for k in range(1000)]
    assert m.rpe_trans_m == pytest.approx(float(np.mean(steps)), rel=1e-9)
    for b in m.per_length:
        assert b.r_rel_deg_per_100m == pytest.approx(
            100.0 * DEG * (b.length_m + 1) * eps / b.length_m, rel=1e-9)


def test_scale_alignment_recovers_a_globally_scaled_estimate(gt07):
    s = 0.37
    est = gt07.copy()
    est[:, :3, 3] *= s
    plain = evaluate_odometry(gt07, est, align="none")
    expected = 100.0 * abs(1 - s) * np.mean(displacement_ratios(gt07, plain.segments))
    assert plain.t_rel_percent == pytest.approx(expected, rel=1e-9)
    fixed = evaluate_odometry(gt07, est, align="scale")
    assert fixed.t_rel_percent < 1e-9 and fixed.ate_rmse_m < 1e-9
    assert fixed.r_rel_deg_per_100m < 1e-5


def test_7dof_recovers_a_similarity_transformed_estimate(gt07):
    rotation = rotation_about([0.2, 1.0, -0.4], 1.1)
    moved = similarity_moved(gt07, 2.5, rotation, np.array([40.0, -5.0, 300.0]))
    m = evaluate_odometry(gt07, moved, align="7dof")
    assert m.t_rel_percent < 1e-9 and m.ate_rmse_m < 1e-8 and m.rpe_trans_m < 1e-9
    np.testing.assert_allclose(align_trajectory(gt07, moved, "7dof"), gt07, atol=1e-9)
    # A rigid motion (s = 1) is undone by 6dof, and already by the first-frame alignment.
    rigid = similarity_moved(gt07, 1.0, rotation, np.array([40.0, -5.0, 300.0]))
    assert evaluate_odometry(gt07, rigid, align="6dof").ate_rmse_m < 1e-8
    assert evaluate_odometry(gt07, rigid, align="none").ate_rmse_m < 1e-8
    # 6dof cannot undo a scale: each t_err stays |1 - 2.5| x the segment's displacement ratio.
    rigid_fit = evaluate_odometry(gt07, moved, align="6dof")
    expected = 100.0 * 1.5 * np.mean(displacement_ratios(gt07, rigid_fit.segments))
    assert rigid_fit.t_rel_percent == pytest.approx(expected, rel=1e-9)


def test_segment_metric_agrees_with_a_plain_loop_re_computation(gt07, est07):
    for align in ("none", "scale"):
        ref_segments, ref_ate, ref_rpe_t, ref_rpe_r = reference_kitti(gt07, est07, align)
        m = evaluate_odometry(gt07, est07, align=align)
        got = [(s.first_frame, s.last_frame, s.length_m) for s in m.segments]
        assert got == [seg[:3] for seg in ref_segments]
        np.testing.assert_allclose([s.t_err for s in m.segments],
                                   [seg[3] for seg in ref_segments], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose([s.r_err for s in m.segments],
                                   [seg[4] for seg in ref_segments], rtol=1e-9, atol=1e-15)
        ref_t = 100.0 * np.mean([seg[3] for seg in ref_segments])
        ref_r = 100.0 * DEG * np.mean([seg[4] for seg in ref_segments])
        assert m.t_rel_percent == pytest.approx(ref_t, rel=1e-9)
        assert m.r_rel_deg_per_100m == pytest.approx(ref_r, rel=1e-9)
        assert m.ate_rmse_m == pytest.approx(ref_ate, rel=1e-9)
        assert m.rpe_trans_m == pytest.approx(ref_rpe_t, rel=1e-9)
        # 1-frame angles are ~1e-4 rad, where arccos turns 1e-16 of round-off into ~1e-12 rad.
        assert m.rpe_rot_deg == pytest.approx(ref_rpe_r, rel=1e-6)
        for b in m.per_length:
            chosen = [seg for seg in ref_segments if seg[2] == b.length_m]
            assert b.n_segments == len(chosen)
            if not chosen:
                assert b.t_rel_percent is None and b.r_rel_deg_per_100m is None
                continue
            assert b.t_rel_percent == pytest.approx(100 * np.mean([c[3] for c in chosen]),
                                                    rel=1e-9)
        if align == "none":
            assert 0.05 < m.t_rel_percent < 10.0  # the perturbation is visible
            rigid = evaluate_odometry(gt07, est07, align="6dof")
            assert rigid.t_rel_percent == pytest.approx(ref_t, rel=1e-9)


def test_pooled_mean_is_over_all_segments_not_over_lengths(gt07, est07):
    m = evaluate_odometry(gt07, est07)
    filled = [b for b in m.per_length if b.n_segments]
    counts = np.array([b.n_segments for b in filled])
    t_by_length = np.array([b.t_rel_percent for b in filled])
    assert counts.sum() == m.n_segments == len(m.segments)
    assert m.t_rel_percent == pytest.approx(float(counts @ t_by_length) / counts.sum(), rel=1e-12)
    assert counts.min() < counts.max()  # so the two kinds of mean can differ
    assert m.t_rel_percent != pytest.approx(float(t_by_length.mean()), rel=1e-6)


def test_segment_errors_custom_lengths_and_step():
    gt = straight_line(101)
    est = straight_line(101, spacing=1.1)
    segs = segment_errors(gt, est, lengths=(10.0,), step=5)
    assert [(s.first_frame, s.last_frame) for s in segs] == [(f, f + 11) for f in range(0, 90, 5)]


def test_short_trajectory_has_no_kitti_metric_but_ate_and_rpe(kitti_mini):
    gt = read_pose_file(kitti_mini / "poses" / "06.txt").poses
    m = evaluate_odometry(gt, perturbed_copy(gt), align="none")
    assert m.n_segments == 0
    assert m.t_rel_percent is None and m.r_rel_deg_per_100m is None and m.r_rel_deg_per_m is None
    assert "17.9 m" in m.note and "100 m" in m.note
    assert 0.0 < m.ate_rmse_m < 5.0 and 0.0 < m.rpe_trans_m < 1.0
    text = json.dumps(m.to_dict(), allow_nan=False)
    assert json.loads(text)["per_length"][0] == {"length_m": 100.0, "n_segments": 0,
                                                 "t_rel_percent": None,
                                                 "r_rel_deg_per_100m": None}


def test_unknown_alignment_is_rejected(gt07):
    with pytest.raises(ValueError, match="6dof"):
        evaluate_odometry(gt07, gt07, align="sim3")


# --------------------------------------------------------------------------- files


@pytest.fixture(scope="module")
def pose_files(tmp_path_factory, gt07, est07):
    folder = tmp_path_factory.mktemp("poses")
    gt_path = write_pose_file(folder / "gt07.txt", gt07)
    est_path = write_pose_file(folder / "est07.txt", est07)
    order = np.random.default_rng(3).permutation(len(est07))
    indexed = write_pose_file(folder / "est07_indexed.txt", est07[order], indices=order)
    return gt_path, est_path, indexed


def test_index_plus_12_numbers_estimate_is_matched_by_frame(pose_files):
    gt_path, est_path, indexed = pose_files
    assert read_pose_file(indexed).indexed
    a = evaluate_pose_files(gt_path, est_path, align="scale").to_dict()
    b = evaluate_pose_files(gt_path, indexed, align="scale").to_dict()
    assert a == b
    assert a["n_segments"] > 300


def test_estimate_with_fewer_poses_is_a_one_line_error(tmp_path, pose_files, est07):
    gt_path, _, _ = pose_files
    short = write_pose_file(tmp_path / "short.txt", est07[:900])
    with pytest.raises(DataError) as err:
        evaluate_pose_files(gt_path, short)
    message = str(err.value)
    assert "\n" not in message and "short.txt" in message and "900" in message
    assert "1101" in message


def test_estimate_with_frames_missing_from_ground_truth_is_an_error(tmp_path, pose_files, est07):
    gt_path, _, _ = pose_files
    indices = np.arange(len(est07))
    indices[-1] = 5000
    odd = write_pose_file(tmp_path / "odd.txt", est07, indices=indices)
    with pytest.raises(DataError, match="5000"):
        evaluate_pose_files(gt_path, odd)


def test_malformed_pose_line_names_its_line_number(tmp_path, pose_files):
    gt_path, est_path, _ = pose_files
    lines = Path(est_path).read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    bad = tmp_path / "bad.txt"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"bad\.txt:3:"):
        evaluate_pose_files(gt_path, bad)


# --------------------------------------------------------------------------- CLI


def test_cli_prints_a_table_and_writes_json(tmp_path, pose_files, capsys):
    from avo_xai.cli.main import main

    gt_path, est_path, _ = pose_files
    out = tmp_path / "out" / "metrics.json"
    code = main(["metrics", "--gt", str(gt_path), "--est", str(est_path), "--align", "7dof",
                 "--json", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "t_rel" in printed and "deg/100m" in printed and "ATE" in printed
    written = json.loads(out.read_text())
    expected = evaluate_pose_files(gt_path, est_path, align="7dof").to_dict()
    assert {k: written[k] for k in expected} == expected
    assert written["est_file"] == str(est_path)
    assert sorted(p.name for p in out.parent.iterdir()) == ["metrics.json"]  # no temp left


def test_cli_bad_input_is_one_line_and_exit_1(tmp_path, pose_files, est07, capsys):
    from avo_xai.cli.main import main

    gt_path, _, _ = pose_files
    short = write_pose_file(tmp_path / "short.txt", est07[:10])
    out = tmp_path / "m.json"
    code = main(["metrics", "--gt", str(gt_path), "--est", str(short), "--json", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert err.count("\n") == 1 and "short.txt" in err and "10 poses" in err
    assert not out.exists()
