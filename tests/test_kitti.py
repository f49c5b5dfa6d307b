"""KITTI odometry reader: real frames of sequence 06 (kitti_mini), real colour frames, and bad
input built in tmp_path."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from avo_xai.data.frames import (
    load_label_image,
    load_rgb,
    parse_frame_range,
    to_image,
)
from avo_xai.data.kitti import (
    KITTI_ROOT_ENV,
    Calibration,
    KittiOdometry,
    KittiSequence,
    normalise_sequence_id,
    read_calib,
    read_times,
    resolve_kitti_root,
)
from avo_xai.data.poses import read_pose_file, write_pose_file
from avo_xai.errors import DataError

FX_06 = 707.0912  # KITTI 06 calib.txt


@pytest.fixture(scope="module")
def seq06(kitti_mini: Path) -> KittiSequence:
    return KittiOdometry(kitti_mini).sequence("06")


def make_layout(root: Path, seq: str = "00", n: int = 4, size: tuple[int, int] = (6, 10),
                camera: str = "image_2", poses: int | None = None) -> Path:
    """A tiny KITTI layout with ``n`` random colour frames and (optionally) ``poses`` poses
    moving 1 m a frame along z."""
    folder = root / "sequences" / seq / camera
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:06d}.png"), rng.integers(0, 256, (*size, 3), dtype=np.uint8))
    if poses is not None:
        traj = np.tile(np.eye(4), (poses, 1, 1))
        traj[:, 2, 3] = np.arange(poses, dtype=float)
        write_pose_file(root / "poses" / f"{seq}.txt", traj)
    return root


# --------------------------------------------------------------------------- real data: kitti_mini


def test_kitti_mini_frames_are_gray_replicated_to_rgb(kitti_mini: Path, seq06: KittiSequence):
    assert KittiOdometry(kitti_mini).sequences() == ["06"]
    assert seq06.camera == "image_0"  # no image_2 on disk: falls back to the gray camera
    assert seq06.n_frames == 16 and seq06.frame_indices == list(range(16))
    assert seq06.image_size == (370, 1226)
    for i in (0, 15):
        rgb = seq06.load_rgb(i)
        assert rgb.shape == (370, 1226, 3) and rgb.dtype == np.uint8
        gray = cv2.imread(str(kitti_mini / "sequences/06/image_0" / f"{i:06d}.png"),
                          cv2.IMREAD_GRAYSCALE)
        for c in range(3):
            np.testing.assert_array_equal(rgb[:, :, c], gray)
    assert seq06.frame_path(7).name == "000007.png"


def test_kitti_mini_calibration_and_times(seq06: KittiSequence):
    calib = seq06.calib
    assert calib.P.keys() == {"P0", "P1"} and calib.Tr is None
    K = calib.K("image_0")
    assert K.shape == (3, 3)
    assert K[0, 0] == pytest.approx(FX_06) and K[1, 1] == pytest.approx(FX_06)
    assert (K[0, 2], K[1, 2]) == pytest.approx((601.8873, 183.1104))
    assert calib.baseline("image_1") == pytest.approx(0.537, abs=0.005)  # KITTI stereo baseline
    with pytest.raises(DataError, match="P2.*P0, P1"):
        calib.K("image_2")
    times = seq06.times
    assert times.shape == (16,) and times[0] == 0.0
    assert np.diff(times) == pytest.approx(np.full(15, 0.1036), abs=0.002)  # 10 Hz camera


def test_kitti_mini_poses_and_relative_poses(seq06: KittiSequence):
    assert seq06.has_ground_truth and "has ground truth" in seq06.ground_truth_note
    poses = seq06.poses
    assert poses.shape == (16, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    steps = np.array([np.linalg.norm(seq06.relative_pose(i)[:3, 3]) for i in range(1, 16)])
    assert np.all((steps > 1.0) & (steps < 1.4))  # about 1.2 m a frame
    assert steps.sum() == pytest.approx(17.9, abs=0.1)  # 17.9 m over the 16 frames kept
    for i in (1, 8, 15):  # P_{i-1} @ rel_i reproduces P_i
        np.testing.assert_allclose(poses[i - 1] @ seq06.relative_pose(i), poses[i], atol=1e-9)
    np.testing.assert_allclose(seq06.relative_poses()[9], seq06.relative_pose(10), atol=1e-12)
    with pytest.raises(DataError, match="frame 0 .* no previous frame"):
        seq06.relative_pose(0)


def test_asking_for_a_missing_camera_names_the_cameras_present(kitti_mini: Path):
    with pytest.raises(DataError, match=r"camera image_2 not found.*cameras present: image_0"):
        KittiOdometry(kitti_mini).sequence("06", camera="image_2")
    assert KittiOdometry(kitti_mini).sequence(6, camera=0).camera == "image_0"


def test_sequence_ids_are_normalised(kitti_mini: Path):
    assert normalise_sequence_id(6) == normalise_sequence_id("6") == "06"
    assert normalise_sequence_id("11") == "11"
    assert KittiOdometry(kitti_mini).sequence("6").seq == "06"
    with pytest.raises(DataError, match="'x6' is not a sequence number"):
        normalise_sequence_id("x6")


def test_frame_ranges_on_kitti_mini(seq06: KittiSequence):
    assert seq06.frames("3:10") == range(3, 10)
    assert seq06.frames("12:") == range(12, 16)
    assert seq06.frames(":5") == range(5)
    assert seq06.frames("15") == range(15, 16)
    assert seq06.frames(None) == range(16)
    with pytest.raises(DataError) as err:
        seq06.frames("10:30")
    msg = str(err.value)
    assert "frames 10:30 out of range for sequence 06" in msg
    assert "0:16 on disk at" in msg and str(seq06.camera_dir) in msg
    with pytest.raises(DataError, match="frame 16 not in sequence 06"):
        seq06.frame_path(16)


@pytest.mark.parametrize("text, expected", [
    ("100:110", range(100, 110)), ("100:", range(100, 120)), (":50", range(50)),
    ("119", range(119, 120)), (" 3 : 7 ", range(3, 7)), (None, range(120)),
])
def test_parse_frame_range_valid(text, expected):
    assert parse_frame_range(text, 120, "sequence 07") == expected


@pytest.mark.parametrize("text, words", [
    ("100:150", ["frames 100:150 out of range for sequence 07", "0:120", "/data/07/image_2"]),
    ("120", ["out of range", "0:120"]),
    ("50:40", ["empty", "END is exclusive"]),
    ("7:7", ["empty"]),
    ("-5:", ["not START:END", "0:120"]),
    ("1:2:3", ["not START:END"]),
    ("abc", ["not START:END"]),
    ("", ["not START:END"]),
])
def test_parse_frame_range_invalid_names_source_and_valid_range(text, words):
    with pytest.raises(DataError) as err:
        parse_frame_range(text, 120, "sequence 07", where="/data/07/image_2")
    for word in words:
        assert word in str(err.value)
    assert "sequence 07" in str(err.value)


def test_image_shape_range_and_pairs(seq06: KittiSequence):
    x = seq06.load_image(3, (128, 416))
    assert x.shape == (3, 128, 416) and x.dtype == np.float32
    assert x.min() >= 0.0 and x.max() <= 1.0 and x.max() - x.min() > 0.5  # real image contrast
    pair = seq06.load_pair(4, (128, 416))
    assert pair.shape == (6, 128, 416)
    np.testing.assert_array_equal(pair[:3], x)
    np.testing.assert_array_equal(pair[3:], seq06.load_image(4, (128, 416)))
    window = seq06.load_window(range(4, 7), (64, 208))
    assert window.shape == (3, 6, 64, 208)
    np.testing.assert_array_equal(window[1], seq06.load_pair(5, (64, 208)))
    # the resized calibration follows the resize (fx scales by the width ratio)
    assert seq06.calib_for_size((185, 613)).K(0)[0, 0] == pytest.approx(FX_06 / 2)


def test_to_image_values_and_channel_order():
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 255  # pure red
    x = to_image(rgb)
    assert x.shape == (3, 4, 6)
    np.testing.assert_allclose(x[0], 1.0)
    np.testing.assert_allclose(x[1:], 0.0)
    np.testing.assert_allclose(to_image(np.full((2, 2, 3), 51, np.uint8)), 0.2, rtol=1e-6)


def test_to_image_area_when_shrinking_linear_when_enlarging():
    # columns 255, 0, 0, 0 repeated: area averaging over 4 columns gives 63.75 everywhere,
    # whereas bilinear sampling would land between two black columns and give 0.
    stripes = np.zeros((8, 16, 3), np.uint8)
    stripes[:, ::4] = 255
    small = to_image(stripes, (2, 4))
    np.testing.assert_allclose(small, 63.75 / 255, atol=1e-6)
    # enlarging [0, 255] to 4 columns by linear interpolation: 0, 63.75, 191.25, 255
    ramp = np.zeros((1, 2, 3), np.uint8)
    ramp[:, 1] = 255
    big = to_image(ramp, (1, 4))[0, 0] * 255
    np.testing.assert_allclose(big, [0, 63.75, 191.25, 255], atol=0.6)


def test_scaled_calibration_follows_cv2_resize():
    """A bright spot at a known sub-pixel place, shrunk by cv2 (INTER_AREA), lands where the
    scaled calibration projects it."""
    K = np.array([[200.0, 0, 150.3], [0, 180.0, 100.7], [0, 0, 1]])
    calib = Calibration(P={"P0": np.hstack([K, np.zeros((3, 1))])})
    point = np.array([0.4, -0.25, 2.0, 1.0])
    u, v, w = calib.P["P0"] @ point
    u, v = u / w, v / w
    yy, xx = np.mgrid[0:200, 0:300]
    spot = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 3.0 ** 2))
    small = cv2.resize(spot, (75, 50), interpolation=cv2.INTER_AREA)  # 1/4 each way
    ys, xs = np.mgrid[0:50, 0:75]
    centroid = ((small * xs).sum() / small.sum(), (small * ys).sum() / small.sum())
    u2, v2, w2 = calib.scaled(0.25, 0.25).P["P0"] @ point
    assert (u2 / w2, v2 / w2) == pytest.approx(centroid, abs=0.02)


# --------------------------------------------------------------------------- pose files


def test_indexed_pose_file_is_keyed_by_frame_index(kitti_mini: Path, tmp_path: Path):
    root = tmp_path / "kitti"
    root.mkdir()
    (root / "sequences").symlink_to((kitti_mini / "sequences").resolve())  # the real frames
    truth = read_pose_file(kitti_mini / "poses" / "06.txt").poses
    indexed = write_pose_file(tmp_path / "indexed.txt", truth, indices=np.arange(16))
    lines = indexed.read_text().splitlines()
    order = np.random.default_rng(1).permutation(16)
    (root / "poses").mkdir()
    (root / "poses" / "06.txt").write_text("\n".join(lines[k] for k in order) + "\n")
    assert read_pose_file(root / "poses" / "06.txt").indices[0] == order[0] != 0  # reordered
    seq = KittiOdometry(root).sequence("06")
    np.testing.assert_allclose(seq.poses, truth, atol=1e-8)
    # an indexed file that lacks a frame on disk names the file and the frame
    (root / "poses" / "06.txt").write_text("\n".join(lines[:11] + lines[12:]) + "\n")
    with pytest.raises(DataError, match=r"06\.txt has no pose for 1 frame.*frames 11\)"):
        _ = KittiOdometry(root).sequence("06").poses


def test_pose_count_mismatch_names_file_and_both_counts(tmp_path: Path):
    root = make_layout(tmp_path, n=4, poses=3)
    with pytest.raises(DataError) as err:
        _ = KittiOdometry(root).sequence("00").poses
    msg = str(err.value)
    assert str(root / "poses" / "00.txt") in msg
    assert "holds 3 poses" in msg and "has 4 frames" in msg


def test_tiny_layout_with_poses_gives_unit_steps(tmp_path: Path):
    seq = KittiOdometry(make_layout(tmp_path, n=4, poses=4)).sequence("00")
    np.testing.assert_allclose(seq.relative_pose(2)[:3, 3], [0, 0, 1])
    assert seq.calib is None and seq.times is None  # optional files absent


# --------------------------------------------------------------------------- bad input


def test_missing_root(tmp_path: Path):
    with pytest.raises(DataError, match=rf"KITTI root .*nowhere does not exist.*{KITTI_ROOT_ENV}"):
        KittiOdometry(tmp_path / "nowhere")
    root = make_layout(tmp_path / "k")
    with pytest.raises(DataError, match="has no sequences/ folder; give its parent"):
        KittiOdometry(root / "sequences")


def test_missing_sequence_names_the_sequences_present(tmp_path: Path):
    root = make_layout(tmp_path, seq="03")
    with pytest.raises(DataError, match=r"sequence 07 not found.*sequences present: 03"):
        KittiOdometry(root).sequence(7)


def test_missing_frame_in_the_middle(tmp_path: Path):
    root = make_layout(tmp_path, n=5)
    (root / "sequences/00/image_2/000002.png").unlink()
    with pytest.raises(DataError, match=r"frame 000002\.png is missing from .*image_2"):
        KittiOdometry(root).sequence("00")


def test_unreadable_image_names_the_file(tmp_path: Path):
    root = make_layout(tmp_path, n=3)
    bad = root / "sequences/00/image_2/000001.png"
    bad.write_bytes(b"\x89PNG truncated")
    seq = KittiOdometry(root).sequence("00")
    assert seq.load_rgb(0).shape == (6, 10, 3)
    with pytest.raises(DataError, match=rf"cannot decode image {bad}"):
        seq.load_rgb(1)
    with pytest.raises(DataError, match="does not exist"):
        load_rgb(tmp_path / "none.png")


def test_image_size_changing_within_a_sequence(tmp_path: Path):
    root = make_layout(tmp_path, n=3, size=(6, 10))
    odd = root / "sequences/00/image_2/000002.png"
    cv2.imwrite(str(odd), np.zeros((7, 10, 3), np.uint8))
    seq = KittiOdometry(root).sequence("00")
    seq.load_pair(1)
    with pytest.raises(DataError, match=rf"{odd} is 10x7 pixels but frame 0 .* is 10x6"):
        seq.load_pair(2)


def test_sequence_without_poses_loads_and_says_so(tmp_path: Path):
    root = make_layout(tmp_path, seq="11", n=3)
    dataset = KittiOdometry(root)
    assert not dataset.has_poses(11)
    seq = dataset.sequence(11)
    assert seq.load_pair(1, (4, 8)).shape == (6, 4, 8)  # inference still works
    assert not seq.has_ground_truth and seq.poses is None
    assert seq.ground_truth_note.startswith("sequence 11 has no ground truth (no poses/11.txt")
    assert "metrics and loss need poses" in seq.ground_truth_note
    with pytest.raises(DataError, match="sequence 11 has no ground truth"):
        seq.relative_pose(1)


def test_bad_calib_and_times(tmp_path: Path):
    calib = tmp_path / "calib.txt"
    calib.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"calib\.txt:1: P0 has 11 numbers"):
        read_calib(calib)
    tr = " ".join(["1 0 0 0.5", "0 1 0 0", "0 0 1 0"])
    calib.write_text(f"P0: {tr}\nTr: {tr}\n")
    assert read_calib(calib).Tr[0, 3] == 0.5 and read_calib(calib).Tr[3, 3] == 1
    times = tmp_path / "times.txt"
    times.write_text("0.0\n0.1\nx\n")
    with pytest.raises(DataError, match=r"times\.txt:3: 'x' is not a number"):
        read_times(times)
    root = make_layout(tmp_path / "k", n=3)
    (root / "sequences/00/times.txt").write_text("0\n0.1\n")
    with pytest.raises(DataError, match="holds 2 times but .* has 3 frames"):
        _ = KittiOdometry(root).sequence("00").times


# --------------------------------------------------------------------------- colour and aux


def test_colour_frames_load_in_rgb_order(real_data: Path, tmp_path: Path):
    folder = tmp_path / "sequences" / "06" / "image_2"
    folder.mkdir(parents=True)
    sources = [real_data / "kitti_color_06" / f"kitti06-{k}-color.png" for k in (12, 13)]
    for i, src in enumerate(sources):
        shutil.copy(src, folder / f"{i:06d}.png")
    seq = KittiOdometry(tmp_path).sequence("06")
    assert seq.camera == "image_2" and seq.image_size == (370, 1226)
    for i, src in enumerate(sources):
        bgr = cv2.imread(str(src), cv2.IMREAD_COLOR)
        rgb = seq.load_rgb(i)
        np.testing.assert_array_equal(rgb, bgr[:, :, ::-1])
        assert np.abs(rgb[..., 0].astype(int) - rgb[..., 2]).mean() > 1  # really colour


def test_auxiliary_folders(tmp_path: Path):
    root = make_layout(tmp_path, n=3, size=(6, 10))
    seq_dir = root / "sequences/00"
    for kind in ("semantic", "dynamic"):
        (seq_dir / kind).mkdir()
        for i in range(3):
            cv2.imwrite(str(seq_dir / kind / f"{i:06d}.png"), np.full((6, 10), 7 + i, np.uint8))
    (seq_dir / "velodyne").mkdir()  # not images: not auxiliary
    (seq_dir / "velodyne" / "000000.bin").write_bytes(b"\0" * 16)
    seq = KittiOdometry(root).sequence("00")
    assert list(seq.aux_folders()) == ["dynamic", "semantic"]
    assert seq.aux_path("semantic", 2) == seq_dir / "semantic" / "000002.png"
    labels = seq.load_aux("semantic", 1)
    assert labels.shape == (6, 10) and labels.dtype == np.uint8 and np.all(labels == 8)
    with pytest.raises(DataError, match=r"no auxiliary folder 'depth'.*present: dynamic, semantic"):
        seq.aux_path("depth", 0)
    (seq_dir / "dynamic" / "000001.png").unlink()
    with pytest.raises(DataError, match=r"dynamic/000001\.png is missing"):
        seq.aux_path("dynamic", 1)


def test_load_rgb_depths_and_channels(tmp_path: Path):
    rgba = np.zeros((3, 4, 4), np.uint8)
    rgba[..., 2] = 200  # red in BGRA order
    rgba[..., 3] = 10
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    np.testing.assert_array_equal(load_rgb(tmp_path / "a.png")[0, 0], [200, 0, 0])
    deep = np.full((3, 4), 65535, np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), deep)
    with pytest.warns(UserWarning, match="16-bit"):
        out = load_rgb(tmp_path / "d.png")
    assert out.dtype == np.uint8 and np.all(out == 255) and out.shape == (3, 4, 3)
    assert load_label_image(tmp_path / "d.png").dtype == np.uint16  # labels are not rescaled


def test_resolve_kitti_root(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    monkeypatch.delenv(KITTI_ROOT_ENV, raising=False)
    assert resolve_kitti_root(None) is None
    monkeypatch.setenv(KITTI_ROOT_ENV, str(tmp_path / "env"))
    assert resolve_kitti_root(None) == tmp_path / "env"
    assert resolve_kitti_root(str(tmp_path / "cli")) == tmp_path / "cli"
