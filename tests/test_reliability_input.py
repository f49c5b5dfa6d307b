"""Bad input gives one-line errors, not silent wrong results or tracebacks (issue 13): pose rows
that are not rotations, a colour frame among gray ones (and the reverse), damaged PNG/JPEG files
(without libpng's own line on stderr), masks of another aspect ratio, RGB-saved label masks,
malformed --seq ranges, a folder given as a checkpoint, a TorchScript file or a checkpoint with
tensors of another shape; sequences without poses still evaluate; ``synth`` is byte-identical."""

from __future__ import annotations

import filecmp
import json
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.analyses.segmentation import SegmentationSource
from avo_xai.cli._analysis import open_sequence
from avo_xai.cli._common import DataSource
from avo_xai.cli.main import main
from avo_xai.data.frames import load_rgb
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.masks import MaskFolder, read_mask, same_aspect
from avo_xai.data.poses import ROTATION_TOLERANCE, read_pose_file
from avo_xai.errors import CheckpointError, DataError
from avo_xai.models.vonet import zoo

N_FRAMES = 13  # frames 0..12 of the kitti_mini fixture, the only ones these tests use
H, W = 370, 1226  # kitti_mini's frame size


def _cli(*args) -> int:
    return main([str(a) for a in args])


def _one_line(err: str) -> str:
    """The error line of a CLI run's stderr, asserting that it is the only line besides progress
    bars (tqdm redraws with carriage returns) and notes."""
    lines = [ln for ln in err.replace("\r", "\n").splitlines()
             if ln.strip() and "frame/s" not in ln and "pair/s" not in ln and "note:" not in ln]
    assert len(lines) == 1, lines
    assert lines[0].startswith("avo-xai: error: "), lines
    return lines[0]


def _mini_root(kitti_mini: Path, dst: Path, seqs: dict[str, bool]) -> Path:
    """A KITTI root with frames 0..12 of kitti_mini's sequence 06 under each id of ``seqs``
    (with poses/NN.txt where the value is True)."""
    src = kitti_mini / "sequences" / "06"
    times = (src / "times.txt").read_text().splitlines()[:N_FRAMES]
    poses = (kitti_mini / "poses" / "06.txt").read_text().splitlines()[:N_FRAMES]
    (dst / "poses").mkdir(parents=True)
    for seq, with_poses in seqs.items():
        folder = dst / "sequences" / seq
        (folder / "image_0").mkdir(parents=True)
        for i in range(N_FRAMES):
            shutil.copy(src / "image_0" / f"{i:06d}.png", folder / "image_0" / f"{i:06d}.png")
        shutil.copy(src / "calib.txt", folder / "calib.txt")
        (folder / "times.txt").write_text("\n".join(times) + "\n")
        if with_poses:
            (dst / "poses" / f"{seq}.txt").write_text("\n".join(poses) + "\n")
    return dst


@pytest.fixture
def root(kitti_mini: Path, tmp_path: Path) -> Path:
    """A private 13-frame copy of kitti_mini (sequence 06, gray image_0, poses), free to modify."""
    return _mini_root(kitti_mini, tmp_path / "kitti", {"06": True})


# --------------------------------------------------------------------------- poses


def test_every_real_kitti_pose_file_is_accepted(real_data: Path, kitti_mini: Path):
    """7 significant digits leave KITTI rotations orthonormal to ~1e-6 only: all must pass
    (ground truth and the ORB-SLAM2 / S-PTAM estimates of sequence 00)."""
    files = sorted((real_data / "kitti_gt_poses").glob("*.txt")) + [kitti_mini / "poses" / "06.txt"]
    files += [real_data / "evo_kitti00" / f"KITTI_00_{k}.txt" for k in ("ORB", "SPTAM")]
    assert len(files) >= 5
    worst = 0.0
    for path in files:
        R = read_pose_file(path).poses[:, :3, :3]
        worst = max(worst, float(np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max()))
    assert 1e-8 < worst < ROTATION_TOLERANCE / 100  # real rounding, far inside the tolerance


def _edit_line(path: Path, lineno: int, edit) -> None:
    lines = path.read_text().splitlines()
    values = [float(v) for v in lines[lineno - 1].split()]
    lines[lineno - 1] = " ".join(str(v) for v in edit(values))
    path.write_text("\n".join(lines) + "\n")


def _doubled_diagonal(v):
    return [2 * x if i in (0, 5, 10) else x for i, x in enumerate(v)]


def _zeros(v):
    return [0.0] * 12


def _reflection(v):
    return [-x if i in (0, 4, 8) else x for i, x in enumerate(v)]  # first column negated


def _nan(v):
    return [float("nan")] + v[1:]


def _inf(v):
    return v[:3] + [float("inf")] + v[4:]


@pytest.mark.parametrize("edit, words", [
    (_doubled_diagonal, "the rotation part is not a rotation (max |R^T R - I| = 3, det 8"),
    (_zeros, "the rotation part is all zeros"),
    (_reflection, "the rotation part is a reflection"),
    (_nan, "NaN or infinite value"),
    (_inf, "NaN or infinite value"),
])
def test_pose_rows_that_are_not_rotations_are_refused_by_file_and_line(root: Path, edit, words: str):
    gt = root / "poses" / "06.txt"
    _edit_line(gt, 5, edit)
    with pytest.raises(DataError) as info:
        read_pose_file(gt)
    msg = str(info.value)
    assert msg.startswith(f"{gt}:5: ") and words in msg and "\n" not in msg
    with pytest.raises(DataError, match=r"06\.txt:5: "):  # before any relative pose is solved for
        KittiOdometry(root).sequence("06").relative_poses()


def test_metrics_cli_refuses_a_doubled_diagonal(root: Path, kitti_mini: Path, capsys):
    """Without the check, metrics reported a changed RPE without a word."""
    est = root / "est.txt"
    shutil.copy(root / "poses" / "06.txt", est)
    _edit_line(est, 7, _doubled_diagonal)
    assert _cli("metrics", "--gt", root / "poses" / "06.txt", "--est", est) == 1
    line = _one_line(capsys.readouterr().err)
    assert f"{est}:7: the rotation part is not a rotation" in line and "fix or remove that pose" in line


# --------------------------------------------------------------------------- gray and colour frames


def test_colour_frame_in_a_gray_sequence_is_refused(root: Path, real_data: Path, tmp_path: Path, tiny_checkpoints,
                                                    capsys):
    odd = root / "sequences" / "06" / "image_0" / "000003.png"
    shutil.copy(real_data / "kitti_color_06" / "kitti06-13-color.png", odd)  # same size, colour
    seq = KittiOdometry(root).sequence("06")
    seq.load_rgb(2)
    with pytest.raises(DataError) as info:
        seq.load_rgb(3)
    assert str(info.value) == (f"{odd} is a colour image but frame 0 of sequence 06 is gray; image_0 is "
                               "KITTI's gray camera: all frames of a sequence must be gray or all colour: "
                               "convert or replace this frame")
    assert _cli("saliency", "--seq", "06", "--frames", "2:5", "--kitti-root", root, "--models",
                tiny_checkpoints["avo"], "--steps", "2", "--no-cache", "--out", tmp_path / "out") == 1
    assert f"{odd} is a colour image" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_gray_frame_in_a_colour_sequence_is_refused(kitti_mini: Path, real_data: Path, tmp_path: Path):
    folder = tmp_path / "sequences" / "06" / "image_2"
    folder.mkdir(parents=True)
    for i, k in enumerate((12, 13)):
        shutil.copy(real_data / "kitti_color_06" / f"kitti06-{k}-color.png", folder / f"{i:06d}.png")
    shutil.copy(kitti_mini / "sequences" / "06" / "image_0" / "000002.png", folder / "000002.png")
    seq = KittiOdometry(tmp_path).sequence("06")
    with pytest.raises(DataError, match=r"000002\.png is a gray image but frame 0 of sequence 06 is colour; "
                                        r"image_2 is KITTI's colour camera"):
        seq.load_pair(2)
    assert seq.is_colour


# --------------------------------------------------------------------------- damaged image files


def _damaged(good: bytes) -> dict[str, bytes]:
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF  # inside the image data: its chunk checksum no longer fits
    return {"header-then-random-bytes": good[:8] + np.random.default_rng(0).bytes(5000),
            "truncated": good[:len(good) // 2], "bit-flip": bytes(flipped)}


@pytest.mark.parametrize("kind", ["header-then-random-bytes", "truncated", "bit-flip"])
def test_damaged_png_is_one_error_without_libpng_output(root: Path, kind: str, capfd):
    """libpng prints 'libpng error: ...' on the process's stderr (fd 2) when OpenCV decodes a
    damaged PNG; the file is refused before it gets there."""
    frame = root / "sequences" / "06" / "image_0" / "000003.png"
    frame.write_bytes(_damaged(frame.read_bytes())[kind])
    capfd.readouterr()
    with pytest.raises(DataError, match=rf"cannot decode image {frame} \(.+\); replace it"):
        KittiOdometry(root).sequence("06").load_rgb(3)
    with pytest.raises(DataError, match=r"cannot be read as an image"):  # masks use the same check
        read_mask(frame)
    assert capfd.readouterr().err == ""


def test_truncated_jpeg_is_refused_saying_so(tmp_path: Path, kitti_mini: Path, capfd):
    """OpenCV 4's libjpeg decodes a truncated JPEG "successfully" (grey below the cut) with a
    "Premature end of JPEG file" line on stderr; OpenCV 5 refuses it without saying why. The
    container check refuses it, silently on stderr, with the reason in the error."""
    gray = cv2.imread(str(kitti_mini / "sequences/06/image_0/000000.png"), cv2.IMREAD_UNCHANGED)
    ok, jpeg = cv2.imencode(".jpg", gray)
    assert ok
    good, cut = tmp_path / "good.jpg", tmp_path / "cut.jpg"
    good.write_bytes(jpeg.tobytes())
    cut.write_bytes(jpeg.tobytes()[: len(jpeg) * 2 // 3])
    assert load_rgb(good).shape == (H, W, 3)
    capfd.readouterr()
    with pytest.raises(DataError, match=r"cut\.jpg \(a truncated JPEG"):
        load_rgb(cut)
    assert capfd.readouterr().err == ""


# --------------------------------------------------------------------------- masks


def _masks(folder: Path, size: tuple[int, int], frames=range(N_FRAMES), rgb: bool = False) -> Path:
    """Label-id masks (building, sky, road) at ``size`` = (H, W), optionally saved as RGB."""
    folder.mkdir()
    h, w = size
    m = np.full((h, w), 11, np.uint8)
    m[: h // 3] = 23
    m[h * 2 // 3:] = 7
    for f in frames:
        cv2.imwrite(str(folder / f"{f:06d}.png"), np.dstack([m] * 3) if rgb else m)
    return folder


def test_same_aspect_allows_rounding_only():
    assert same_aspect((185, 613), (H, W)) and same_aspect((740, 2452), (H, W))
    assert same_aspect((186, 613), (H, W))  # a pixel of rounding
    assert not same_aspect((370, 613), (H, W)) and not same_aspect((128, 416), (H, W))


def test_masks_of_another_aspect_ratio_are_refused_unless_asked(root: Path, tmp_path: Path):
    squashed = _masks(tmp_path / "squashed", (H, W // 2))
    seq = KittiOdometry(root).sequence("06")
    refused = SegmentationSource(MaskFolder(squashed), "test", seq.image_size)
    with pytest.raises(DataError) as info:
        refused.require(range(1, 4))  # the first mask is decoded (and refused) up front
    assert str(info.value) == (f"mask {squashed / '000001.png'} is 613x370 pixels but the frames are 1226x370, "
                               "another aspect ratio; give masks of the frames' shape, or pass --resize-masks "
                               "(resize_masks=True) to stretch them")
    stretched = SegmentationSource(MaskFolder(squashed), "test", seq.image_size, resize_masks=True)
    assert stretched.labels(2, (96, 312)).shape == (96, 312)
    assert stretched.notes == ["masks are 370x613 but the frames 370x1226, another aspect ratio: stretched "
                               "with nearest neighbour (--resize-masks)"]
    halved = SegmentationSource(MaskFolder(_masks(tmp_path / "half", (185, 613))), "test", seq.image_size)
    assert halved.labels(2, (96, 312)).shape == (96, 312)  # same aspect ratio: resized, no flag needed
    assert halved.notes == ["masks are 185x613 but the frames 370x1226: resized with nearest neighbour"]


def test_resize_masks_flag_of_consistency_and_loss(root: Path, tmp_path: Path, tiny_checkpoints, capsys):
    squashed = _masks(tmp_path / "squashed", (H, W // 2))
    base = ["--seq", "06", "--frames", "2:5", "--kitti-root", root, "--seg-masks", squashed,
            "--models", tiny_checkpoints["deepvo"]]
    assert _cli("consistency", *base, "--steps", "2", "--no-cache", "--out", tmp_path / "c") == 1
    line = _one_line(capsys.readouterr().err)
    assert "000001.png is 613x370 pixels but the frames are 1226x370" in line and "--resize-masks" in line
    assert not (tmp_path / "c").exists()
    assert _cli("loss", *base, "--backend", "torch", "--out", tmp_path / "l") == 1
    assert "another aspect ratio" in _one_line(capsys.readouterr().err) and not (tmp_path / "l").exists()
    assert _cli("consistency", *base, "--steps", "2", "--no-cache", "--resize-masks", "--out", tmp_path / "c") == 0
    assert "stretched with nearest neighbour (--resize-masks)" in capsys.readouterr().out
    notes = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert "stretched with nearest neighbour" in json.dumps(notes)


def test_rgb_saved_label_mask_points_to_the_ids_encoding(root: Path, tmp_path: Path, tiny_checkpoints, capsys):
    masks = _masks(tmp_path / "rgb", (H, W), rgb=True)
    with pytest.raises(DataError, match=r"its three channels are equal.*--mask-encoding ids"):
        read_mask(masks / "000001.png")
    assert read_mask(masks / "000001.png", encoding="ids").max() == 23
    assert _cli("consistency", "--seq", "06", "--frames", "2:5", "--kitti-root", root, "--seg-masks", masks,
                "--models", tiny_checkpoints["deepvo"], "--steps", "2", "--no-cache", "--out", tmp_path / "c") == 1
    line = _one_line(capsys.readouterr().err)
    assert "000001.png holds colours" in line and "pass --mask-encoding ids" in line


# --------------------------------------------------------------------------- CLI options


@pytest.mark.parametrize("cmd, text, message", [
    ("saliency", "07-03", "--seq 07-03: a range runs upwards, e.g. 03-07"),
    ("saliency", "a-b", "--seq a-b: not a sequence id or range; give ids like 07, a list 03,05 or a range 03-07"),
    ("evaluate", "07-03", "--seq 07-03: a range runs upwards, e.g. 03-07"),
    ("evaluate", "6-", "--seq 6-: not a sequence id or range; give ids like 07, a list 03,05 or a range 03-07"),
])
def test_malformed_seq_ranges_are_one_line(root: Path, tmp_path: Path, cmd: str, text: str, message: str, capsys):
    assert _cli(cmd, "--seq", text, "--kitti-root", root, "--out", tmp_path / "o") == 1
    assert _one_line(capsys.readouterr().err) == f"avo-xai: error: {message}"


def test_synth_seqs_range_runs_upwards(tmp_path: Path, capsys):
    assert _cli("synth", "--seqs", "07-03", "--out", tmp_path / "s") == 1
    assert _one_line(capsys.readouterr().err) == "avo-xai: error: --seqs 07-03: a range runs upwards, e.g. 03-07"


def test_frames_from_zero_say_that_frame_one_runs_first(root: Path, capsys):
    source = DataSource(root=root, label="test", builtin=False)
    _, frames = open_sequence(source, "06", None, "0:5")
    assert frames == range(1, 5)
    assert capsys.readouterr().err == ("avo-xai: note: --frames 0:5: frame 0 has no previous frame; running "
                                       "frames 1:5\n")
    _, frames = open_sequence(source, "06", None, None)  # all frames: no range was asked for
    assert frames == range(1, N_FRAMES) and capsys.readouterr().err == ""


def test_models_given_a_folder_say_so_and_list_its_checkpoints(tmp_path: Path, tiny_checkpoints, capsys):
    folder = tmp_path / "runs"
    folder.mkdir()
    with pytest.raises(CheckpointError, match=r"runs is a folder, not a checkpoint \(it holds no \.pt files\)"):
        zoo.resolve(str(folder))
    shutil.copy(tiny_checkpoints["avo"], folder / "avo-tiny.pt")
    assert _cli("export", "--model", folder, "--out", tmp_path / "m.onnx") == 1
    assert _one_line(capsys.readouterr().err) == (
        f"avo-xai: error: {folder} is a folder, not a checkpoint (it holds avo-tiny.pt); give a checkpoint "
        "file inside it, e.g. the --out of `avo-xai train`")


def test_export_input_size_errors_name_that_option(tmp_path: Path, tiny_checkpoints, capsys):
    assert _cli("export", "--model", tiny_checkpoints["avo"], "--input-size", "big", "--out", tmp_path / "m.onnx") == 1
    assert _one_line(capsys.readouterr().err) == ("avo-xai: error: --input-size 'big': give HEIGHTxWIDTH, "
                                                  "e.g. 128x416")


def test_torchscript_file_as_checkpoint_is_one_line_without_torch_warning(tmp_path: Path, capfd):
    script = tmp_path / "script.pt"
    with warnings.catch_warnings():  # torch.jit.script itself is deprecated; the file still occurs
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(torch.nn.Linear(2, 2)).save(str(script))
    assert _cli("export", "--model", script, "--out", tmp_path / "m.onnx") == 1
    err = capfd.readouterr().err
    assert _one_line(err) == (f"avo-xai: error: {script} is not a readable torch checkpoint (RuntimeError); "
                              "give a file written by `avo-xai train`")
    assert "TorchScript" not in err


def test_checkpoint_with_a_tensor_of_another_shape_is_one_line(tmp_path: Path, tiny_checkpoints, capsys):
    payload = torch.load(tiny_checkpoints["avo"], weights_only=True)
    payload["state_dict"]["head.weight"] = payload["state_dict"]["head.weight"].t().contiguous()
    edited = tmp_path / "edited.pt"
    torch.save(payload, edited)
    assert _cli("export", "--model", edited, "--out", tmp_path / "m.onnx") == 1
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"avo-xai: error: {edited}: weights do not fit avo/tiny (size mismatch for head.weight")
    assert line.endswith("the file is damaged or was edited")


# --------------------------------------------------------------------------- evaluate without poses


def test_evaluate_writes_trajectories_of_sequences_without_poses(kitti_mini: Path, tmp_path: Path,
                                                                 tiny_checkpoints, capsys):
    """KITTI 11-21 have no poses: their trajectories are written, their metrics are empty and said
    to need ground truth; the sequences with poses are evaluated as usual."""
    root = _mini_root(kitti_mini, tmp_path / "kitti", {"06": True, "11": False})
    out = tmp_path / "eval"
    assert _cli("evaluate", "--seq", "06,11", "--kitti-root", root, "--models", tiny_checkpoints["avo"],
                "--backend", "torch", "--out", out) == 0
    stdout = capsys.readouterr().out
    name = f"avo:{tiny_checkpoints['avo'].stem}"
    assert f"note: {name} on 11: sequence 11 has no ground truth" in stdout and "trajectory written" in stdout
    assert len(read_pose_file(out / name / "11.txt")) == N_FRAMES
    assert sorted(p.name for p in (out / "gt").iterdir()) == ["06.txt"]
    records = {(r["model"], r["seq"]): r for r in json.loads((out / "metrics.json").read_text())}
    assert records[(name, "11")]["t_rel_percent"] is None and records[(name, "11")]["ate_rmse_m"] is None
    assert records[(name, "06")]["ate_rmse_m"] is not None
    assert (name, "11") in records and ("zero-motion", "11") not in records
    table1 = pd.read_csv(out / "table1.csv", index_col=0, dtype=str, keep_default_na=False)
    assert table1.loc["11", name] == "n/a"  # (06 too: 13 frames hold no 100 m segment for t_rel)
    assert pd.read_csv(out / "ate_rmse_m.csv", index_col=0)[name].notna().tolist() == [True, False]
    # only sequences without poses (no metric column has a value): a traceback before the fix
    assert _cli("evaluate", "--seq", "11", "--kitti-root", root, "--models", tiny_checkpoints["avo"],
                "--backend", "torch", "--out", tmp_path / "eval11") == 0
    assert "sequence 11 has no ground truth" in capsys.readouterr().out
    assert len(read_pose_file(tmp_path / "eval11" / name / "11.txt")) == N_FRAMES
    assert not (tmp_path / "eval11" / "gt").exists()


# --------------------------------------------------------------------------- synth reproducibility


def test_synth_twice_with_one_seed_gives_byte_identical_folders(tmp_path: Path, capsys):
    args = ["synth", "--seqs", "04", "--frames", "3", "--size", "32x104", "--workers", "1", "--seed", "7"]
    assert _cli(*args, "--out", tmp_path / "a") == 0
    assert _cli(*args, "--out", tmp_path / "b") == 0
    assert "frames/s" in capsys.readouterr().out  # timings are printed, not written
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert len(files) == 4 * 3 + 4  # images, semantics, moving masks, instances + calib, times, synthetic.json, poses
    for rel in files:
        assert filecmp.cmp(tmp_path / "a" / rel, tmp_path / "b" / rel, shallow=False), rel
    info = json.loads((tmp_path / "a" / "sequences" / "04" / "synthetic.json").read_text())
    assert "seconds" not in info and info["seed"] == 7
