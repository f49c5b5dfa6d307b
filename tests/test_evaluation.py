"""Evaluation over sequences, ONNX export and agreement, the zoo."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.predict import predict_sequence
from avo_xai.models.vonet.checkpoint import load_checkpoint
from avo_xai.models.onnx_cache import onnx_session
from avo_xai.models.vonet.onnx import export_step

#: the issue's bar for the shipped small models on built-in 07 (they read 8.3 and 9.5 %; see the README)
SHIPPED_T_REL_07 = 10.0


def test_onnx_step_agrees_with_torch(tiny_checkpoints, tmp_path):
    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    model = ckpt.build_model()
    path = export_step(model, tmp_path / "s.onnx")
    sess = onnx_session(path, threads=1)
    g = torch.Generator().manual_seed(0)
    for batch in (1, 3):  # the batch dimension is dynamic
        pair = torch.rand(batch, 6, *ckpt.input_size, generator=g) - 0.5
        h = torch.randn(batch, 2, 32, generator=g) * 0.3
        c = torch.randn(batch, 2, 32, generator=g) * 0.3
        xi, (h2, c2) = model.step(pair, (h, c))
        out = sess.run(None, {"pair": pair.numpy(), "h": h.numpy(), "c": c.numpy()})
        for got, want in zip(out, (xi, h2, c2)):
            assert np.abs(got - want.detach().numpy()).max() < 1e-4


def test_backends_give_the_same_trajectory(tiny_checkpoints, kitti_mini, tmp_path):
    ckpt = load_checkpoint(tiny_checkpoints["deepvo"])
    model = ckpt.build_model()
    seq = KittiOdometry(kitti_mini).sequence("06")
    stack = FrameStack.load(seq, range(16), ckpt.input_size, progress=False)
    a = predict_sequence(model, stack, "torch", progress=False)
    b = predict_sequence(model, stack, "onnxruntime", onnx_path=export_step(model, tmp_path / "d.onnx"),
                         progress=False)
    assert a.xi.shape == (15, 6) and np.abs(a.xi - b.xi).max() < 1e-4
    assert np.allclose(a.poses[0], np.eye(4)) and np.abs(a.poses - b.poses).max() < 1e-3


def test_evaluate_cli_writes_the_bundle(tiny_checkpoints, kitti_mini, tmp_path, capsys):
    root = tmp_path / "kitti"
    shutil.copytree(kitti_mini, root)
    shutil.copytree(root / "sequences" / "06", root / "sequences" / "11")  # no poses: like KITTI 11-21
    out = tmp_path / "ev"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = main(["evaluate", "--seq", "06,11", "--models", models, "--kitti-root", str(root), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    printed = capsys.readouterr().out
    assert "no ground truth" in printed
    records = json.loads((out / "metrics.json").read_text())
    by = {(r["model"], r["seq"]): r for r in records}
    assert by[("avo:avo-tiny", "11")]["t_rel_percent"] is None and "no ground truth" in by[("avo:avo-tiny", "11")]["note"]
    # kitti_mini is 18 m long: no 100 m segment, so t_rel is absent with a reason, ATE is there
    assert by[("zero-motion", "06")]["t_rel_percent"] is None and by[("zero-motion", "06")]["ate_rmse_m"] > 10
    for m in ("avo:avo-tiny", "deepvo:deepvo-tiny"):
        for s in ("06", "11"):
            poses = np.loadtxt(out / m / f"{s}.txt")
            assert poses.shape == (16, 12)
    assert (out / "table1.csv").is_file() and "| seq |" in (out / "table1.md").read_text()
    assert (out / "trajectory_06.png").is_file()
    html = (out / "report.html").read_text()
    assert "Table 1" in html and "data:image/png;base64" in html
    assert json.loads((out / "manifest.json").read_text())["kind"] == "evaluate"


def test_export_and_zoo_cli(tiny_checkpoints, tmp_path, capsys):
    assert main(["export", "--model", str(tiny_checkpoints["avo"]), "--out", str(tmp_path / "a.onnx")]) == 0
    assert (tmp_path / "a.onnx").stat().st_size > 10_000
    capsys.readouterr()
    assert main(["zoo", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["name"] for r in rows} == {"avo", "deepvo"}


def test_shipped_weights_are_registered_and_learned_ego_motion():
    from avo_xai.models.vonet import zoo

    rows = {r["name"]: r for r in zoo.entries()}
    for name in ("avo", "deepvo"):
        r = rows[name]
        assert r["installed"], f"{name} weights missing from the package"
        assert r["arch"] == name and r["config"] == "small" and r["size_mb"] <= 10.0
        assert r["train_seqs"] == ["00", "01", "02", "08", "09"]
        assert len(r["sha256"]) == 64
        # trained on learned axis weights, selected by them; the zoo also gives the paper's loss
        assert r["loss_weighting"] == "learned" and 0.5 < r["val_paper_loss"] < 3.0
        assert r["val_paper_loss"] != r["val_loss"]
        # learned ego-motion: well below the zero-motion baseline on every test sequence
        zero = load_checkpoint(r["file"]).provenance["zero_motion_t_rel_percent"]
        assert set(r["metrics"]) == {"03", "04", "05", "06", "07", "10"}
        for seq, m in r["metrics"].items():
            assert m["t_rel_percent"] < 0.7 * zero[seq], (name, seq)
        assert r["metrics"]["07"]["t_rel_percent"] <= SHIPPED_T_REL_07


def test_shipped_weights_reach_their_recorded_metric_on_builtin_07():
    """Recompute, do not trust the stamp: both zoo models over all of built-in sequence 07."""
    from avo_xai.data.builtin import ensure_builtin
    from avo_xai.evaluation.evaluate import evaluate_models
    from avo_xai.models.vonet import zoo

    root = ensure_builtin(["07"], progress=False)
    models = {name: zoo.load(name) for name in ("avo", "deepvo")}
    result = evaluate_models(models, root, ["07"], progress=False)
    zero = result.metrics_of("zero-motion", "07").t_rel_percent
    for name, (_, ckpt) in models.items():
        t_rel = result.metrics_of(name, "07").t_rel_percent
        assert t_rel == pytest.approx(ckpt.provenance["metrics"]["07"]["t_rel_percent"], abs=0.05)
        assert t_rel <= SHIPPED_T_REL_07 and t_rel < 0.25 * zero


def test_mirrored_evaluation_drives_the_mirror_image_sequence(tiny_checkpoints, kitti_mini, real_data, tmp_path,
                                                               capsys):
    from avo_xai.data.poses import read_pose_file
    from avo_xai.evaluation.evaluate import evaluate_models
    from avo_xai.evaluation.metrics import evaluate_odometry
    from avo_xai.geometry import mirror_poses, relative_poses, se3_exp, se3_log

    # the KITTI metric is the same for a drive and its mirror image (real KITTI 04, a drifting estimate)
    gt = read_pose_file(real_data / "kitti_gt_poses" / "04.txt").poses
    rel = relative_poses(gt)
    drift = se3_exp(np.tile([0.01, 0.0, -0.02, 0.0, 0.002, 0.0], (len(rel), 1)))
    poses = [gt[0]]
    for step in rel @ drift:
        poses.append(poses[-1] @ step)
    est = np.stack(poses)
    plain, mirrored = evaluate_odometry(gt, est), evaluate_odometry(mirror_poses(gt), mirror_poses(est))
    assert plain.t_rel_percent > 1.0
    assert mirrored.t_rel_percent == pytest.approx(plain.t_rel_percent, rel=1e-9)
    assert mirrored.r_rel_deg_per_100m == pytest.approx(plain.r_rel_deg_per_100m, rel=1e-9)
    # mirrored motion: lateral translation and yaw / roll change sign (as training's --flip)
    xi, xi_m = se3_log(rel), se3_log(relative_poses(mirror_poses(gt)))
    assert np.allclose(xi_m, xi * [-1, 1, 1, 1, -1, -1], atol=1e-9)

    ckpt = load_checkpoint(tiny_checkpoints["deepvo"])
    model = ckpt.build_model()
    result = evaluate_models({"d": (model, ckpt)}, kitti_mini, ["06"], mirror=True, progress=False)
    seq_gt = KittiOdometry(kitti_mini).sequence("06").poses
    assert np.allclose(result.ground_truth["06-mirrored"], mirror_poses(seq_gt))
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(16), ckpt.input_size, progress=False)
    assert torch.equal(stack.mirrored().model_pairs(model, 1, 4), stack.model_pairs(model, 1, 4).flip(-1))
    flipped = predict_sequence(model, stack.mirrored(), "torch", start_pose=mirror_poses(seq_gt)[0], progress=False)
    got = result.predictions[("d", "06-mirrored")]
    assert got.seq == "06-mirrored" and np.allclose(got.xi, flipped.xi, atol=1e-6)
    table = result.table1()
    assert list(table.index) == ["06", "06-mirrored", "mean (as recorded)", "mean (mirrored)", "mean"]
    assert not np.allclose(got.xi, result.predictions[("d", "06")].xi, atol=1e-3)
    zero = {r.seq: r.metrics.ate_rmse_m for r in result.records if r.model == "zero-motion"}
    assert zero["06-mirrored"] == pytest.approx(zero["06"], rel=1e-9)

    out = tmp_path / "ev"
    assert main(["evaluate", "--seq", "06", "--models", str(tiny_checkpoints["avo"]), "--kitti-root", str(kitti_mini),
                 "--mirror", "--out", str(out)]) == 0, capsys.readouterr().err
    seqs = {r["seq"] for r in json.loads((out / "metrics.json").read_text())}
    assert seqs == {"06", "06-mirrored"}
    assert (out / "gt" / "06-mirrored.txt").is_file() and (out / "trajectory_06-mirrored.png").is_file()
