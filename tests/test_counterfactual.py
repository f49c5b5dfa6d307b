"""avo-xai counterfactual (issue 25): the generator renders the same drive with objects removed or
frozen, exactly; real frames are inpainted; the effect on a model is measured with the state of
the original sequence held."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.analyses.counterfactual import run_counterfactual
from avo_xai.analyses.interventions import RenderedIntervention, inpainted_intervention, intervention_for
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.synthetic import SequenceSpec, write_sequence
from avo_xai.data.synthetic.edits import SceneEdit, generated_world, parse_edit
from avo_xai.errors import DataError
from avo_xai.models.protocol import ModelCard, as_vo_model

SIZE = (64, 208)


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """A small generated root: sequence 00 without traffic, 01 with much of it (30 frames each)."""
    root = tmp_path_factory.mktemp("worlds")
    write_sequence(SequenceSpec("00", 30, *SIZE, seed=3, traffic=0.0), root, workers=1, progress=False)
    write_sequence(SequenceSpec("01", 30, *SIZE, seed=3, traffic=3.0), root, workers=1, progress=False)
    return root


def _seq(root, seq):
    return KittiOdometry(root).sequence(seq)


class Region(torch.nn.Module):
    """Forward speed from the pixels of one image region only (no state, native input size)."""

    input_size = SIZE
    context = "none"

    def __init__(self, rows: slice, cols: slice) -> None:
        super().__init__()
        self.rows, self.cols = rows, cols

    def step(self, pair, state):
        part = pair[:, :, self.rows, self.cols]
        tz = 0.5 + (part[:, 3:] - part[:, :3]).abs().mean(dim=(1, 2, 3)) + 0.3 * part[:, 3:].mean(dim=(1, 2, 3))
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), None


def _region_model(rows: slice, cols: slice, name: str):
    model = as_vo_model(Region(rows, cols), name)
    return model, ModelCard(kind="region", arch="region", path=None, sha256=name.encode().hex().ljust(64, "0")[:64],
                            input_size=SIZE)


def _cli(*args):
    return main([str(a) for a in args])


# -- the edits --------------------------------------------------------------------------------------
def test_without_moving_objects_remove_and_freeze_leave_the_pair_byte_identical_and_the_effect_zero(worlds):
    seq = _seq(worlds, "00")
    models = {"left": _region_model(slice(None), slice(0, 104), "left"),
              "whole": _region_model(slice(None), slice(None), "whole")}
    for kind in ("remove-moving", "freeze-moving"):
        iv = intervention_for(seq, SceneEdit(kind))
        assert isinstance(iv, RenderedIntervention)
        for t in (1, 12, 29):
            prev, cur = iv.pair(t)
            assert np.array_equal(prev.rgb, seq.load_rgb(t - 1)) and np.array_equal(cur.rgb, seq.load_rgb(t))
            assert not prev.changed.any() and not cur.changed.any()
        run = run_counterfactual(models, seq, range(1, 30), iv, progress=False)
        assert (run.effects["delta_trans_m"] == 0).all() and (run.effects["delta_rot_deg"] == 0).all()
        assert (run.effects["moving_area"].isna()).all()  # no masks were given: unknown, not zero


def test_the_changed_pixels_of_an_edited_frame_lie_on_the_removed_objects(worlds):
    seq = _seq(worlds, "01")
    world = generated_world(seq.seq_dir)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))  # 3 pixels each way: anti-aliased rims
    for edit in ("remove-moving", "freeze-moving", "remove-class:car"):
        iv = intervention_for(seq, parse_edit(edit))
        changed_frames = 0
        for t in (2, 14, 20):
            _, cur = iv.pair(t)
            diff = (cur.rgb != seq.load_rgb(t)).any(axis=2)
            near = cv2.dilate(cur.changed.astype(np.uint8), kernel) > 0
            assert not (diff & ~near).any(), (edit, t, int((diff & ~near).sum()))
            changed_frames += bool(diff.any())
        assert changed_frames >= 2, edit  # the edit did change frames that have such objects
    # what is removed is gone: no moving pixels left, and the dynamic masks of the edited frame say so
    iv = intervention_for(seq, parse_edit("remove-moving"))
    assert world.render(14).dynamic.any() and not iv.frame(14).dynamic.any()
    # freeze-moving keeps the objects (occlusion kept): moving pixels remain in the pair's second frame
    frozen = intervention_for(seq, parse_edit("freeze-moving")).pair(14)[1]
    assert frozen.dynamic.any()


def test_a_model_that_reads_one_region_feels_only_the_objects_inside_it(worlds):
    seq = _seq(worlds, "01")
    iv = intervention_for(seq, parse_edit("remove-moving"))
    frames = range(10, 16)
    changed = np.zeros(SIZE, bool)
    for t in frames:
        for fr in iv.pair(t):
            changed |= fr.changed
    cols = changed.any(axis=0)
    free = np.flatnonzero(~np.convolve(cols, np.ones(9), "same").astype(bool))  # 4 px away from any change
    busy = np.flatnonzero(cols)
    assert len(free) >= 8 and len(busy) >= 8
    outside = slice(int(free[0]), int(free[0]) + 8) if np.all(np.diff(free[:8]) == 1) else slice(int(free[-8]),
                                                                                               int(free[-1]) + 1)
    assert not cols[outside].any()
    inside = slice(int(busy[len(busy) // 2]) - 4, int(busy[len(busy) // 2]) + 4)
    models = {"outside": _region_model(slice(None), outside, "outside"),
              "inside": _region_model(slice(None), inside, "inside")}
    effects = run_counterfactual(models, seq, frames, iv, progress=False).effects
    # outside: nothing but float32 rounding of an output near 1 (a pair's bytes differ elsewhere)
    assert (effects.loc[effects.model == "outside", "delta_trans_m"] < 1e-6).all()
    assert (effects.loc[effects.model == "inside", "delta_trans_m"] > 1e-3).any()
    # the same through the edited context (a stateless model: the same pairs, the same effects)
    edited = run_counterfactual(models, seq, frames, iv, context="edited", progress=False).effects
    np.testing.assert_allclose(edited["delta_trans_m"], effects["delta_trans_m"], atol=1e-6)


def test_freeze_moving_equals_the_original_where_the_objects_do_not_move(worlds):
    seq = _seq(worlds, "01")
    world = generated_world(seq.seq_dir)
    # make every object stand still at frame 14: the frozen frame is the frame itself
    boxes = world.boxes_at(14)
    assert boxes.moving.any()
    world.boxes_at = lambda f, _b=world.boxes_at: _still(_b(f))
    iv = RenderedIntervention(world, SceneEdit("freeze-moving"), seq)
    _, cur = iv.pair(14)
    assert not cur.changed.any()
    assert np.array_equal(cur.rgb, world.render(14).rgb)


def _still(boxes):
    boxes.moving[:] = False
    return boxes


def test_the_effect_depends_on_the_state_only_with_the_edited_context(worlds, tiny_checkpoints):
    from avo_xai.models.registry import load_model

    seq = _seq(worlds, "01")
    model, ckpt = load_model(str(tiny_checkpoints["avo"]), "cpu")
    iv = intervention_for(seq, parse_edit("remove-moving"))
    seg = RenderedMoving(seq)
    kept = run_counterfactual({"avo": (model, ckpt)}, seq, range(20, 24), iv, moving=seg, progress=False)
    lived = run_counterfactual({"avo": (model, ckpt)}, seq, range(20, 24), iv, context="edited", moving=seg,
                               progress=False)
    # the original estimates agree; the edited differ, because the state now comes from the edited world
    np.testing.assert_allclose(kept.effects["orig_trans_m"], lived.effects["orig_trans_m"], atol=1e-5)
    assert not np.allclose(kept.effects["edited_trans_m"], lived.effects["edited_trans_m"], atol=1e-6)
    assert (kept.effects["moving_area"] > 0).all()
    summary = kept.summary().set_index("statistic")
    assert summary.loc["delta_trans_m", "estimate"] == pytest.approx(kept.effects["delta_trans_m"].mean())
    assert np.isnan(summary.loc["delta_trans_m_without_moving", "estimate"])  # every frame has moving objects


def test_the_drive_in_the_edited_world_is_scored_against_the_ground_truth(worlds, tiny_checkpoints):
    """trajectory_errors: the original run's drive is the model's own trajectory over the range
    (its yaw bias the mean yaw error of its steps), the edited run's differs, and the original
    context (no drive in an edited world) gives none."""
    from avo_xai.analyses.counterfactual import trajectory_errors
    from avo_xai.evaluation.metrics import evaluate_odometry
    from avo_xai.geometry import integrate_increments, se3_exp, se3_log
    from avo_xai.models.registry import load_model

    seq = _seq(worlds, "01")
    model, ckpt = load_model(str(tiny_checkpoints["avo"]), "cpu")
    iv = intervention_for(seq, parse_edit("remove-moving"))
    frames = range(1, 30)
    lived = run_counterfactual({"avo": (model, ckpt)}, seq, frames, iv, context="edited", progress=False)
    drives = trajectory_errors(lived.effects, seq).set_index("run")
    assert list(drives.index) == ["original", "edited"] and (drives["frames"] == "1:30").all()
    e = lived.effects.sort_values("frame")
    xi = e[[f"orig_xi_{i}" for i in range(6)]].to_numpy()
    gt = np.asarray(seq.poses)[0:30]
    expected = evaluate_odometry(gt, np.asarray(integrate_increments(se3_exp(xi), gt[0])))
    assert drives.loc["original", "ate_rmse_m"] == pytest.approx(expected.ate_rmse_m)
    yaw_gt = np.degrees(se3_log(seq.relative_poses()[0:29])[:, 4])
    assert drives.loc["original", "yaw_bias_deg"] == pytest.approx(np.mean(np.degrees(xi[:, 4]) - yaw_gt))
    assert drives.loc["edited", "ate_rmse_m"] != pytest.approx(drives.loc["original", "ate_rmse_m"])
    kept = run_counterfactual({"avo": (model, ckpt)}, seq, range(20, 24), iv, progress=False)
    assert trajectory_errors(kept.effects, seq).empty


class RenderedMoving:
    """The moving-object masks of a generated sequence (its dynamic folder)."""

    def __init__(self, seq):
        self.seq = seq

    def __call__(self, frame, size):
        m = cv2.imread(str(self.seq.seq_dir / "dynamic" / f"{frame:06d}.png"), cv2.IMREAD_GRAYSCALE)
        return cv2.resize((m > 0).astype(np.uint8), size[::-1], interpolation=cv2.INTER_NEAREST) > 0


# -- the command ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_counterfactual_on_builtin_07_writes_frames_effects_and_a_report(tiny_checkpoints, tmp_path, capsys):
    out = tmp_path / "cf"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert _cli("counterfactual", "--seq", "07", "--frames", "100:150", "--edit", "remove-moving", "--models", models,
                "--out", out) == 0, capsys.readouterr().err
    said = capsys.readouterr().out
    effects = pd.read_csv(out / "effects.csv")
    avo, deepvo = list(dict.fromkeys(effects["model"]))
    assert f"remove-moving, {avo}: the estimate moves" in said and f"{avo} - {deepvo}" in said
    assert len(effects) == 100 and set(effects["frame"]) == set(range(100, 150))
    assert (effects["moving_area"] > 0).mean() > 0.5 and (effects["delta_trans_m"] >= 0).all()
    assert (effects["orig_trans_error_m"].notna()).all()
    written = sorted((out / "frames" / "remove-moving").glob("*.png"))
    assert [p.name for p in written] == [f"{t:06d}.png" for t in range(99, 150)]
    assert cv2.imread(str(written[10])).shape[:2] == (128, 416)
    assert len(list((out / "frames" / "remove-moving" / "changed").glob("*.png"))) == 51
    summary = pd.read_csv(out / "effect_summary.csv")
    assert {"delta_trans_m", "trans_error_change_m", "delta_trans_m_with_moving"} <= set(summary["statistic"])
    row = summary[(summary.statistic == "delta_trans_m") & (summary.model == avo)].iloc[0]
    assert row["ci_low"] <= row["estimate"] <= row["ci_high"]
    assert (out / "effect_differences.csv").is_file()
    html = (out / "report.html").read_text()
    assert "Counterfactual: remove-moving on sequence 07" in html and "Frame by frame" in html and "beside the moving-object area" in html
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["interventions"][0]["exact"] is True and manifest["kind"] == "counterfactual"
    # the report is rebuilt from the folder alone
    assert _cli("report", "--from", out, "--out", tmp_path / "again.html") == 0, capsys.readouterr().err


def test_counterfactual_on_kitti_inpaints_the_classes_of_the_masks(kitti_mini, tiny_checkpoints, tmp_path, capsys):
    seq = KittiOdometry(kitti_mini).sequence("06")
    masks = tmp_path / "masks"
    masks.mkdir()
    h, w = seq.image_size
    for t in range(0, 8):  # a "car" (Cityscapes id 26) box that slides right, on road (7) elsewhere
        m = np.full((h, w), 7, np.uint8)
        m[200:300, 300 + 20 * t: 500 + 20 * t] = 26
        cv2.imwrite(str(masks / f"{t:06d}.png"), m)
    out = tmp_path / "cf"
    assert _cli("counterfactual", "--seq", "06", "--frames", "3:8", "--kitti-root", kitti_mini, "--edit",
                "remove-class:car", "--edit", "remove-moving", "--seg-masks", masks, "--models",
                tiny_checkpoints["avo"], "--out", out) == 0, capsys.readouterr().err
    err = capsys.readouterr().err
    assert "approximate: inpainted" in err
    effects = pd.read_csv(out / "effects.csv")
    assert set(effects["edit"]) == {"remove-class:car", "remove-moving"} and len(effects) == 10
    assert (effects["edited_area"] > 0.03).all() and (effects["delta_trans_m"] > 0).all()
    frame = cv2.imread(str(out / "frames" / "remove-class-car" / "000005.png"), cv2.IMREAD_UNCHANGED)
    original = cv2.imread(str(seq.frame_path(5)), cv2.IMREAD_UNCHANGED)
    assert frame.shape[:2] == original.shape[:2]
    gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    outside = np.ones((h, w), bool)
    outside[195:305, 295 + 100: 505 + 100] = False
    assert np.abs(gray.astype(int) - original.astype(int))[outside].max() <= 1  # only the car's pixels change
    html = (out / "report.html").read_text()
    assert "approximate: inpainted" in html


def test_bad_edits_are_one_line_errors_before_any_work(kitti_mini, worlds, tiny_checkpoints, tmp_path, capsys):
    base = ["counterfactual", "--models", tiny_checkpoints["avo"]]
    cases = [
        (["--seq", "01", "--frames", "2:4", "--kitti-root", worlds, "--edit", "remove-class:spaceship"],
         "not a Cityscapes class"),
        (["--seq", "01", "--frames", "2:4", "--kitti-root", worlds, "--edit", "remove-class:road"],
         "cannot remove"),
        (["--seq", "01", "--frames", "2:4", "--kitti-root", worlds, "--edit", "teleport"], "not an edit"),
        (["--seq", "01", "--frames", "2:4", "--kitti-root", worlds, "--edit", "freeze-moving", "--context", "edited"],
         "--context original"),
        (["--seq", "06", "--frames", "2:4", "--kitti-root", kitti_mini, "--edit", "remove-moving"], "--seg-masks"),
        (["--seq", "06", "--frames", "2:4", "--kitti-root", kitti_mini, "--edit", "freeze-moving"],
         "only the built-in world"),
    ]
    for k, (args, words) in enumerate(cases):
        out = tmp_path / f"out{k}"
        assert _cli(*base, *args, "--out", out) == 1, args
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1, (args, err)
        assert not out.exists()


def test_a_sequence_that_differs_from_its_generator_record_is_refused(worlds, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(worlds, root)
    frame = root / "sequences" / "01" / "image_2" / "000010.png"
    img = cv2.imread(str(frame))
    img[0, 0] = 255 - img[0, 0]
    cv2.imwrite(str(frame), img)
    iv = intervention_for(_seq(root, "01"), parse_edit("remove-moving"))
    with pytest.raises(DataError, match="differs from what the generator renders"):
        iv.pair(11)


def test_inpainting_needs_masks_and_known_classes(kitti_mini):
    seq = KittiOdometry(kitti_mini).sequence("06")
    with pytest.raises(DataError, match="--seg-masks"):
        intervention_for(seq, parse_edit("remove-class:car"))

    class Masks:  # a segmentation source of one class only
        origin = "test masks"

        class label_set:  # noqa: N801
            classes = [type("C", (), {"name": "road", "value": 7})()]

    with pytest.raises(DataError, match="have no class car"):
        inpainted_intervention(seq, parse_edit("remove-class:car"), Masks())
