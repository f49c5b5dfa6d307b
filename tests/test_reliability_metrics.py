"""The KITTI metric on estimates that start late or skip frames (issue 13), as kitti-odom-eval
evaluates its "frame index + 12 numbers" files: segments of the ground-truth path counted only
where the estimate has both their first and last frame, ATE over the frames present, RPE over
the consecutive pairs present."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from avo_xai.data.poses import read_pose_file, write_pose_file
from avo_xai.errors import DataError
from avo_xai.evaluation import evaluate_odometry, evaluate_pose_files

DEG = 180.0 / math.pi
LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)


@pytest.fixture(scope="module")
def gt09(real_data):
    """KITTI 09: the sequence of kitti-odom-eval's example estimate."""
    return real_data / "kitti_gt_poses" / "09.txt"


@pytest.fixture(scope="module")
def gt07(real_data):
    return real_data / "kitti_gt_poses" / "07.txt"


def noisy(gt: np.ndarray, seed: int = 5) -> np.ndarray:
    """gt's frame steps re-integrated with scale noise and small rotations (a plausible VO drift)."""
    rng = np.random.default_rng(seed)
    out = [gt[0].copy()]
    for k in range(len(gt) - 1):
        step = np.linalg.inv(gt[k]) @ gt[k + 1]
        step[:3, 3] *= 1.0 + 0.03 * rng.normal()
        a = 3e-4 * rng.normal()
        c, s = math.cos(a), math.sin(a)
        yaw = np.eye(4)
        yaw[0, 0], yaw[0, 2], yaw[2, 0], yaw[2, 2] = c, s, -s, c
        out.append(out[-1] @ step @ yaw)
    return np.stack(out)


def kept_frames(n: int) -> np.ndarray:
    """Every frame but the first 30 and every 7th."""
    return np.array([k for k in range(n) if k >= 30 and k % 7 != 0])


def kitti_odom_eval_reference(gt: np.ndarray, est: dict[int, np.ndarray], scale: bool):
    """kitti-odom-eval's ``eval`` for an estimate held as {frame: pose}, written as plain loops
    from its description: both trajectories re-expressed from the estimate's first frame (the
    ground-truth frames the estimate lacks as well, where kitti-odom-eval leaves them as they
    are), optional least-squares scale over the frames present, distances over every
    ground-truth frame, start frames every 10, the strict '>' end-frame rule, a segment only where
    the estimate has its first and last frame; ATE over the frames present; RPE over (k, k+1)
    both present. Returns (segments, ATE, RPE m, RPE deg)."""
    first = min(est)
    g0, p0 = np.linalg.inv(gt[first]), np.linalg.inv(est[first])
    G = [g0 @ g for g in gt]
    P = {k: p0 @ est[k] for k in sorted(est)}
    if scale:
        num = sum(float(np.dot(P[k][:3, 3], G[k][:3, 3])) for k in P)
        den = sum(float(np.dot(P[k][:3, 3], P[k][:3, 3])) for k in P)
        for k in P:
            P[k] = P[k].copy()
            P[k][:3, 3] *= num / den
    dist = [0.0]
    for k in range(1, len(G)):
        dist.append(dist[-1] + math.sqrt(sum((G[k][i, 3] - G[k - 1][i, 3]) ** 2 for i in range(3))))
    segments = []
    for f in range(0, len(G), 10):
        for length in LENGTHS:
            last = next((i for i in range(f, len(G)) if dist[i] > dist[f] + length), -1)
            if last == -1 or last not in P or f not in P:
                continue
            e = np.linalg.inv(np.linalg.inv(P[f]) @ P[last]) @ (np.linalg.inv(G[f]) @ G[last])
            t = math.sqrt(e[0, 3] ** 2 + e[1, 3] ** 2 + e[2, 3] ** 2)
            r = math.acos(max(min(0.5 * (e[0, 0] + e[1, 1] + e[2, 2] - 1.0), 1.0), -1.0))
            segments.append((f, last, float(length), t / length, r / length))
    ate = math.sqrt(sum(float(np.sum((G[k][:3, 3] - P[k][:3, 3]) ** 2)) for k in P) / len(P))
    rpe_t, rpe_r = [], []
    for k in P:
        if k + 1 in P:
            e = np.linalg.inv(np.linalg.inv(G[k]) @ G[k + 1]) @ (np.linalg.inv(P[k]) @ P[k + 1])
            rpe_t.append(float(np.linalg.norm(e[:3, 3])))
            rpe_r.append(math.acos(max(min(0.5 * (np.trace(e[:3, :3]) - 1.0), 1.0), -1.0)))
    return segments, ate, float(np.mean(rpe_t)), DEG * float(np.mean(rpe_r))


# --------------------------------------------------------------------------- zero error, counts


@pytest.mark.parametrize("align", ["none", "scale", "6dof", "7dof"])
def test_ground_truth_with_frames_removed_gives_zero_error(gt07, tmp_path, align):
    gt = read_pose_file(gt07).poses
    keep = kept_frames(len(gt))
    est = write_pose_file(tmp_path / "07.txt", gt[keep], indices=keep)
    m = evaluate_pose_files(gt07, est, align=align)
    # zero up to rounding (arccos near 1 turns 1e-16 into 1e-8 rad, as for the full gt against itself)
    assert m.t_rel_percent < 1e-9 and m.r_rel_deg_per_100m < 1e-5
    assert m.ate_rmse_m < 1e-8 and m.rpe_trans_m < 1e-9 and m.rpe_rot_deg < 1e-5
    assert m.n_missing_frames == 30 + len(range(35, len(gt), 7)) == len(gt) - len(keep)
    full = evaluate_pose_files(gt07, gt07)
    assert full.n_segments_skipped == 0 and full.n_missing_frames == 0
    assert m.n_segments + m.n_segments_skipped == full.n_segments
    # which segments survive: both ends among the kept frames, start frames every 10 of the gt
    have = set(keep.tolist())
    expected = [(s.first_frame, s.last_frame) for s in full.segments
                if s.first_frame in have and s.last_frame in have]
    assert [(s.first_frame, s.last_frame) for s in m.segments] == expected
    assert m.n_segments_skipped == len(full.segments) - len(expected) > 0


def test_skipped_segment_count_on_a_straight_line_as_counted_by_hand(tmp_path):
    """320 frames 1 m apart: the segment (f, L) ends at f + L + 1 (the first frame strictly past
    L). Start frames 0..210 for 100 m (22 segments), 0..110 for 200 m (12), 0 and 10 for 300 m (2):
    36 in all. Without the first 30 frames and every 7th one: 100 m keeps f in 30..210 except
    f = 70, 140, 210 (f multiple of 7) and f = 60, 130, 200 (f + 101 multiple of 7): 13; 200 m keeps
    30..110 except 70 and 30, 100 (f + 201 multiple of 7): 6; 300 m keeps none. 19 evaluated, 17
    skipped; 30 + 41 (35, 42, ..., 315) = 71 frames missing."""
    gt = np.tile(np.eye(4), (320, 1, 1))
    gt[:, 2, 3] = np.arange(320.0)
    keep = kept_frames(320)
    gt_path = write_pose_file(tmp_path / "gt.txt", gt)
    est_path = write_pose_file(tmp_path / "est.txt", gt[keep], indices=keep)
    m = evaluate_pose_files(gt_path, est_path)
    assert (m.n_segments, m.n_segments_skipped, m.n_missing_frames) == (19, 17, 71)
    assert [b.n_segments for b in m.per_length] == [13, 6, 0, 0, 0, 0, 0, 0]
    assert sorted(s.first_frame for s in m.segments if s.length_m == 200) == [40, 50, 60, 80, 90, 110]
    assert m.t_rel_percent == pytest.approx(0.0, abs=1e-12) and m.ate_rmse_m == pytest.approx(0.0, abs=1e-12)
    # RPE pairs: (k, k+1) both kept, k in 30..318 with neither k nor k+1 a multiple of 7
    assert m.n_rpe_pairs == sum(1 for k in range(30, 319) if k % 7 and (k + 1) % 7)
    # the library call: the estimate's ground-truth positions as ``frames``
    assert evaluate_odometry(gt, gt[keep], frames=keep).to_dict() == m.to_dict()
    with pytest.raises(ValueError, match="increasing"):
        evaluate_odometry(gt, gt[keep], frames=keep[::-1])


# --------------------------------------------------------------------------- kitti-odom-eval


# kitti-odom-eval's per-segment output for its own example estimate result/example_0/09.txt
# (frames 2..1590, frame index + 12 numbers), as committed in the fork enguang2/kitti-odom-eval
# (result/example_0/errors/09.txt, rows "first_frame r_err t_err length speed"). The end frame
# follows from its speed column, speed = length / (0.1 * (last - first + 1)).
KOE_EXAMPLE_0_09 = [  # (first_frame, length, speed)
    (10, 100, 9.009009009009008), (10, 200, 9.75609756097561), (10, 300, 10.714285714285714),
    (10, 400, 10.666666666666666), (10, 500, 10.570824524312895), (10, 600, 10.544815465729348),
    (10, 700, 10.37037037037037), (10, 800, 10.376134889753565), (20, 100, 9.615384615384615),
    (20, 800, 10.471204188481675), (150, 100, 10.204081632653061), (150, 300, 10.909090909090908),
    (220, 100, 13.333333333333334), (230, 100, 13.6986301369863), (290, 100, 10.416666666666664),
    (290, 600, 10.526315789473685), (1370, 100, 14.492753623188404), (1370, 200, 12.269938650306749),
    (1380, 200, 11.494252873563218), (1390, 200, 11.049723756906076), (1400, 100, 14.492753623188404),
    (1430, 100, 12.19512195121951), (1440, 100, 10.1010101010101), (1450, 100, 9.25925925925926),
    (1460, 100, 8.547008547008547),
]
# the file's last rows, from start frame 1370 on: (first_frame, length)
KOE_EXAMPLE_0_09_TAIL = [(1370, 100), (1370, 200), (1380, 100), (1380, 200), (1390, 100), (1390, 200),
                         (1400, 100), (1410, 100), (1420, 100), (1430, 100), (1440, 100), (1450, 100),
                         (1460, 100)]


def test_segments_of_kitti_odom_eval_example_that_starts_at_frame_2(gt09, tmp_path):
    """kitti-odom-eval's example estimate of 09 starts at frame 2: start frame 0 has no segment,
    and every end frame is the one kitti-odom-eval chose."""
    gt = read_pose_file(gt09).poses
    frames = np.arange(2, len(gt))
    est = write_pose_file(tmp_path / "09.txt", noisy(gt)[frames], indices=frames)
    m = evaluate_pose_files(gt09, est, align="7dof")
    ours = {(s.first_frame, int(s.length_m)): s.last_frame for s in m.segments}
    for first, length, speed in KOE_EXAMPLE_0_09:
        assert ours[(first, length)] == first + round(length / (0.1 * speed)) - 1
    assert min(s.first_frame for s in m.segments) == 10
    assert sorted(k for k in ours if k[0] >= 1370) == KOE_EXAMPLE_0_09_TAIL
    assert m.n_segments_skipped == 8 and m.n_missing_frames == 2  # start frame 0, all 8 lengths


@pytest.mark.parametrize("align", ["none", "scale"])
@pytest.mark.parametrize("case", ["late start", "late start and gaps"])
def test_partial_estimate_agrees_with_kitti_odom_eval_procedure(gt07, tmp_path, align, case):
    gt = read_pose_file(gt07).poses
    est_all = noisy(gt)
    est_all[:, :3, 3] *= 0.03  # monocular scale, as kitti-odom-eval's example
    frames = np.arange(40, len(gt))
    if case == "late start and gaps":
        frames = frames[(frames % 13 != 0) & ((frames < 500) | (frames > 560))]
    rng = np.random.default_rng(1)
    order = rng.permutation(len(frames))  # index + 12 numbers: lines in any order
    est = write_pose_file(tmp_path / "est.txt", est_all[frames][order], indices=frames[order])
    m = evaluate_pose_files(gt07, est, align=align)
    back = read_pose_file(est)  # the reference reads what the file holds (10 significant digits)
    ref_segments, ate, rpe_t, rpe_r = kitti_odom_eval_reference(gt, back.as_dict(), scale=align == "scale")
    assert [(s.first_frame, s.last_frame, s.length_m) for s in m.segments] == [r[:3] for r in ref_segments]
    assert np.allclose([s.t_err for s in m.segments], [r[3] for r in ref_segments], rtol=1e-9, atol=1e-12)
    assert np.allclose([s.r_err for s in m.segments], [r[4] for r in ref_segments], rtol=1e-9, atol=1e-12)
    # ATE: kitti-odom-eval's positions are seen from the estimate's first ground-truth pose, ours
    # in the ground-truth frame; that pose's stored rotation is orthonormal only to ~1e-9, which
    # moves positions hundreds of metres out by ~1e-6 m
    assert m.ate_rmse_m == pytest.approx(ate, rel=1e-7)
    # rotation angles of ~1e-4 rad through arccos near 1 carry ~1e-9 rad of rounding
    assert m.rpe_trans_m == pytest.approx(rpe_t, rel=1e-9) and m.rpe_rot_deg == pytest.approx(rpe_r, rel=1e-6)
    assert m.n_missing_frames == len(gt) - len(frames) and m.n_segments_skipped > 0


def test_no_consecutive_frames_leaves_rpe_undefined(gt07, tmp_path):
    gt = read_pose_file(gt07).poses
    frames = np.arange(0, len(gt), 2)
    est = write_pose_file(tmp_path / "even.txt", gt[frames], indices=frames)
    m = evaluate_pose_files(gt07, est)
    assert m.rpe_trans_m is None and m.rpe_rot_deg is None and m.n_rpe_pairs == 0
    assert "RPE is undefined" in m.note and m.t_rel_percent is not None
    json.dumps(m.to_dict(), allow_nan=False)


# --------------------------------------------------------------------------- errors and the CLI


def test_estimate_index_not_in_ground_truth_is_one_line_error(gt07, tmp_path):
    gt = read_pose_file(gt07).poses
    frames = kept_frames(len(gt))
    indices = frames.copy()
    indices[-1] = 9999
    odd = write_pose_file(tmp_path / "odd.txt", gt[frames], indices=indices)
    with pytest.raises(DataError) as err:
        evaluate_pose_files(gt07, odd)
    message = str(err.value)
    assert "\n" not in message and "odd.txt" in message and "9999" in message and "07.txt" in message


def test_short_file_without_indices_is_still_refused_with_a_hint(gt07, tmp_path):
    gt = read_pose_file(gt07).poses
    short = write_pose_file(tmp_path / "short.txt", gt[:1000])
    with pytest.raises(DataError) as err:
        evaluate_pose_files(gt07, short)
    message = str(err.value)
    assert "\n" not in message and "short.txt" in message and "frame index" in message


def test_cli_reports_skipped_segments_and_missing_frames(gt07, tmp_path, capsys):
    from avo_xai.cli.main import main

    gt = read_pose_file(gt07).poses
    keep = kept_frames(len(gt))
    est = write_pose_file(tmp_path / "07.txt", noisy(gt)[keep], indices=keep)
    out = tmp_path / "m.json"
    assert main(["metrics", "--gt", str(gt07), "--est", str(est), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    expected = evaluate_pose_files(gt07, est)
    written = json.loads(out.read_text())
    assert written["n_missing_frames"] == expected.n_missing_frames == len(gt) - len(keep)
    assert written["n_segments_skipped"] == expected.n_segments_skipped > 0
    assert written["n_estimate_frames"] == len(keep)
    assert f"({expected.n_missing_frames} missing)" in printed
    assert f"segments skipped {expected.n_segments_skipped}" in printed

    bad = write_pose_file(tmp_path / "bad.txt", gt[keep], indices=keep + 5000)
    assert main(["metrics", "--gt", str(gt07), "--est", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("avo-xai: error:") and "bad.txt" in err
