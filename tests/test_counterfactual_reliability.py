"""counterfactual (issue 34): every rendered frame is checked against the disk, an edit that
changes no pixel is flagged or refused, the drive is the model's own composition (as evaluate's),
and the yaw bias's sign follows the project's convention (positive is a right turn)."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.analyses.counterfactual import (
    NO_PIXEL_FLAG,
    YAW_BIAS_WORDS,
    effect_summary,
    run_counterfactual,
    trajectory_errors,
)
from avo_xai.analyses.interventions import InpaintedIntervention, intervention_for
from avo_xai.cli.main import main
from avo_xai.data.builtin import BUILTIN_SEED
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.synthetic import SequenceSpec, write_sequence
from avo_xai.data.synthetic.edits import parse_edit
from avo_xai.errors import AvoXaiError
from avo_xai.evaluation.prediction import yaw_deg
from avo_xai.geometry import integrate_xi
from avo_xai.models.protocol import ModelCard, as_vo_model
from helpers import one_error_line

SIZE = (64, 208)


def _cli(*args):
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def world07(tmp_path_factory):
    """Sequence 07 of the built-in generator (its seed), small and short: 10 frames at 64x208."""
    root = tmp_path_factory.mktemp("world07")
    write_sequence(SequenceSpec("07", 10, *SIZE, seed=BUILTIN_SEED, traffic=3.0), root, workers=1, progress=False)
    return root


class Mean(torch.nn.Module):
    """Forward speed from the mean of the pair (no state): any changed pixel moves it."""

    input_size = SIZE
    context = "none"

    def step(self, pair, state):
        tz = 0.5 + pair[:, 3:].mean(dim=(1, 2, 3)) - 0.3 * pair[:, :3].mean(dim=(1, 2, 3))
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), None


def _mean_model():
    return as_vo_model(Mean(), "mean"), ModelCard(kind="mean", arch="mean", path=None, sha256="0" * 64,
                                                  input_size=SIZE)


# -- item 2: every frame of a world is checked ----------------------------------------------------------
def test_a_world_altered_in_a_late_frame_is_refused_naming_that_frame(world07, tiny_checkpoints, tmp_path, capsys):
    """The issue's case, scaled: built-in 07 copied as a KITTI root, frame 6's left 50 columns
    inverted (200 of 416 at the built-in size); the first frames match, so a check of the first
    rendered frame alone passed it."""
    root = tmp_path / "copy"
    shutil.copytree(world07, root)
    path = root / "sequences" / "07" / "image_2" / "000006.png"
    img = cv2.imread(str(path))
    img[:, :50] = 255 - img[:, :50]
    cv2.imwrite(str(path), img)
    out = tmp_path / "cf"
    assert _cli("counterfactual", "--seq", "07", "--frames", "2:8", "--kitti-root", root, "--edit", "remove-moving",
                "--models", tiny_checkpoints["avo"], "--out", out) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "000006.png (frame 6) differs from what the generator renders" in line and "regenerate" in line
    assert not out.exists()
    seq = KittiOdometry(root).sequence("07")
    with pytest.raises(AvoXaiError, match=r"000006.png \(frame 6\) differs"):  # the edited world too
        run_counterfactual({"mean": _mean_model()}, seq, range(2, 8), intervention_for(seq, parse_edit("remove-moving")),
                           context="edited", progress=False)
    # the pairs before the altered frame still run: only frames an effect uses are compared
    run = run_counterfactual({"mean": _mean_model()}, seq, range(2, 6), intervention_for(seq, parse_edit(
        "remove-moving")), progress=False)
    assert len(run.effects) == 4


# -- item 5: an edit that changes no pixel ------------------------------------------------------------------
def _car_masks(whole: set[int], empty: set[int]):
    """A car box on every frame, the whole frame on ``whole``, nothing on ``empty``."""

    def removed(frame, size):
        m = np.zeros(size, bool)
        if frame in whole:
            m[:] = True
        elif frame not in empty:
            m[150:250, 300 + 20 * frame:500 + 20 * frame] = True
        return m

    return removed


def test_masks_of_the_whole_frame_give_a_flagged_pair_left_out_of_the_summary(kitti_mini):
    """Frames 4 and 5 masked whole: inpainting has nothing to fill from, the pair (4, 5) is the
    original pair although its edited area is 1. It is flagged and the summary leaves it out; the
    pairs the edit does change, and the pair it marks nothing in (7, 8), are measured."""
    seq = KittiOdometry(kitti_mini).sequence("06")
    iv = InpaintedIntervention(seq, _car_masks(whole={4, 5}, empty={7, 8}), "remove-class:car", "test masks")
    with pytest.warns(UserWarning, match=r"frames 5 \(1 of 6\) but changes none of them"):
        run = run_counterfactual({"mean": _mean_model()}, seq, range(3, 9), iv, progress=False)
    e = run.effects.set_index("frame")
    assert e[NO_PIXEL_FLAG].to_dict() == {3: False, 4: False, 5: True, 6: False, 7: False, 8: False}
    assert e.loc[5, "edited_area"] == 1.0 and e.loc[5, "delta_trans_m"] == 0.0
    assert e.loc[8, "edited_area"] == 0.0  # nothing marked: a true zero effect, not flagged
    assert (e.loc[[3, 4, 6, 7], "delta_trans_m"] > 0).all()
    s = run.summary().set_index("statistic").loc["delta_trans_m"]
    assert s["frames"] == 5
    assert s["estimate"] == pytest.approx(e.loc[[3, 4, 6, 7, 8], "delta_trans_m"].mean())
    # a table read back from effects.csv (the flag as text) is filtered the same way
    back = run.effects.assign(**{NO_PIXEL_FLAG: run.effects[NO_PIXEL_FLAG].map(str)})
    assert effect_summary(back).set_index("statistic").loc["delta_trans_m", "frames"] == 5


def test_masks_of_the_whole_frame_on_every_frame_are_refused(kitti_mini, tiny_checkpoints, tmp_path, capsys):
    seq = KittiOdometry(kitti_mini).sequence("06")
    iv = InpaintedIntervention(seq, _car_masks(whole=set(range(16)), empty=set()), "remove-class:car", "test")
    with pytest.raises(AvoXaiError, match="marks 100 % of the pixels of every pair of frames 3:6 but changes none"):
        run_counterfactual({"mean": _mean_model()}, seq, range(3, 6), iv, progress=False)
    masks = tmp_path / "masks"
    masks.mkdir()
    h, w = seq.image_size
    for t in range(0, 6):
        cv2.imwrite(str(masks / f"{t:06d}.png"), np.full((h, w), 26, np.uint8))  # Cityscapes car, everywhere
    out = tmp_path / "cf"
    assert _cli("counterfactual", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--edit",
                "remove-class:car", "--seg-masks", masks, "--models", tiny_checkpoints["avo"], "--out", out) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "changes none of them" in line and "--seg-masks" in line
    assert not out.exists()


# -- item 8: the drive is the model's own composition --------------------------------------------------
def _deepvo_pytorch(tmp_path):
    from avo_xai.models.deepvo_pytorch import DeepVOPytorchNet, load_deepvo_pytorch

    size = (64, 192)
    torch.manual_seed(0)
    net = DeepVOPytorchNet(size, hidden=16, widths=(8, 8, 16, 16, 16, 16, 32, 32, 32)).eval()
    with torch.no_grad():  # outputs of a driving scale: angles ~0.1 rad, translation ~1 m
        net.linear.weight.mul_(3.0)
        net.linear.bias.copy_(torch.tensor([0.15, -0.05, 0.08, 0.3, -0.1, 1.2]))
    path = tmp_path / "t00_im64x192.model.train"
    torch.save(net.state_dict(), path)
    return load_deepvo_pytorch(path, size)


class _Kept:
    """An intervention whose edited frames are rendered once for the whole test."""

    def __init__(self, iv) -> None:
        self.iv, self.name, self.method, self.exact, self.edits_context = iv, iv.name, iv.method, iv.exact, True
        self._frames = {}

    def frame(self, frame):
        if frame not in self._frames:
            self._frames[frame] = self.iv.frame(frame)
        return self._frames[frame]

    def pair(self, frame):
        return self.frame(frame - 1), self.frame(frame)


def test_a_deepvo_pytorch_drive_is_the_same_in_counterfactual_and_evaluate(world07, tmp_path):
    """DeepVO-pytorch composes its Euler sums, not se(3) increments: counterfactual's drive of the
    original frames is evaluate's, and that of the edited world is evaluate's on the edited
    frames; the integral of exp(xi) is another drive."""
    from avo_xai.data.frames import resize_rgb
    from avo_xai.evaluation.evaluate import evaluate_models
    from avo_xai.evaluation.metrics import evaluate_odometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.predict import predict_sequence

    model, card = _deepvo_pytorch(tmp_path)
    seq = KittiOdometry(world07).sequence("07")
    gt = np.asarray(seq.poses)
    iv = _Kept(intervention_for(seq, parse_edit("remove-moving")))
    evaluated = evaluate_models({"dvp": (model, card)}, world07, ["07"], zero_motion=False, progress=False)
    own = evaluated.predictions[("dvp", "07")].poses
    size = tuple(card.input_size)
    n = seq.n_frames
    edited = FrameStack(sequence=seq, frames=range(n), size=size,
                        data=np.stack([resize_rgb(iv.frame(f).rgb, size).transpose(2, 0, 1) for f in range(n)]))
    own_edited = predict_sequence(model, edited, start_pose=gt[0], progress=False).poses
    for frames in (range(1, n), range(4, n)):
        run = run_counterfactual({"dvp": (model, card)}, seq, frames, iv, context="edited", progress=False)
        drives = run.trajectory_errors().set_index("run")
        a = frames.start - 1
        for name, poses in (("original", own), ("edited", own_edited)):
            seen = gt[a] @ np.linalg.inv(poses[a]) @ poses[a:]  # evaluate's drive over the range
            expected = evaluate_odometry(gt[a:], seen)
            assert drives.loc[name, "ate_rmse_m"] == pytest.approx(expected.ate_rmse_m, rel=1e-5, abs=1e-6), name
            assert drives.loc[name, "path_length_m"] == pytest.approx(expected.path_length_m, rel=1e-5), name
        if frames.start == 1:
            assert evaluated.metrics_of("dvp", "07").ate_rmse_m == pytest.approx(drives.loc["original", "ate_rmse_m"],
                                                                                 rel=1e-5)
        # the integral of xi is not the model's drive (what trajectory_errors gave before)
        e = run.effects.sort_values("frame")
        xi = e[[f"orig_xi_{i}" for i in range(6)]].to_numpy()
        integrated = evaluate_odometry(gt[a:], np.asarray(integrate_xi(xi, start=gt[a])))
        assert abs(integrated.ate_rmse_m - drives.loc["original", "ate_rmse_m"]) > 1e-3


# -- item 8: the sign of the yaw bias ---------------------------------------------------------------------
class _Drive:
    """A sequence stand-in with ground-truth poses only (what trajectory_errors reads)."""

    has_ground_truth = True

    def __init__(self, poses):
        self.poses = poses

    def relative_poses(self):
        return np.linalg.inv(self.poses[:-1]) @ self.poses[1:]


def test_a_drive_that_turns_right_more_than_the_truth_has_the_sign_the_report_gives_it():
    """Positive yaw is a right turn (toward the camera's +x, evaluation/prediction.py): a model
    that adds a right turn to a straight drive heads to +x (atan2(dx, dz) grows), its yaw bias is
    positive, and the report's sentence says positive means right more."""
    n = 20
    truth = np.tile([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], (n, 1))  # straight ahead along z
    gt = np.asarray(integrate_xi(truth))
    model = truth + [0.0, 0.0, 0.0, 0.0, np.radians(0.5), 0.0]
    est = np.asarray(integrate_xi(model))
    heading = np.degrees(np.arctan2(est[-1, 0, 3] - est[-2, 0, 3], est[-1, 2, 3] - est[-2, 2, 3]))
    assert est[-1, 0, 3] > 1.0 and heading > 5.0  # it drives off to the right of the truth
    effects = pd.DataFrame({"model": "m", "frame": range(1, n + 1), "edit": "e", "context": "edited",
                            **{f"orig_xi_{i}": model[:, i] for i in range(6)},
                            **{f"edited_xi_{i}": truth[:, i] for i in range(6)}})
    drives = trajectory_errors(effects, _Drive(gt)).set_index("run")
    assert drives.loc["original", "yaw_bias_deg"] == pytest.approx(0.5)
    assert drives.loc["edited", "yaw_bias_deg"] == pytest.approx(0.0, abs=1e-9)
    assert yaw_deg(est[1]) > 0  # the convention's own yaw: positive, a right turn
    assert "positive: it turns right more" in YAW_BIAS_WORDS and "negative: left more" in YAW_BIAS_WORDS


def test_the_report_of_a_drive_gives_the_yaw_bias_sentence(world07, tmp_path):
    from avo_xai.analyses.counterfactual import write_counterfactual
    from avo_xai.cli._common import resolve_data

    seq = KittiOdometry(world07).sequence("07")
    iv = intervention_for(seq, parse_edit("remove-moving"))
    run = run_counterfactual({"mean": _mean_model()}, seq, range(1, 6), iv, context="edited", progress=False)
    assert not run.effects[NO_PIXEL_FLAG].any()  # a rendered edit changes what it marks
    out = write_counterfactual(run, tmp_path / "cf", resolve_data(world07, ["07"]))
    html = (out / "report.html").read_text()
    assert YAW_BIAS_WORDS.split(" (")[0] in html and "positive: it turns right more" in html
