"""Each object alone (issue 36): every object's causal effect on a re-rendered world, each
method's mass on it, and the scores that say which method agrees with the interventions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.stats.agreement import agreement_scores, object_masses, spearman_rows
from avo_xai.analyses.object_effects import RenderedObjects, run_object_effects
from avo_xai.attribution.engine import AttributionSettings
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.synthetic import SequenceSpec, write_sequence
from avo_xai.models.protocol import ModelCard, as_vo_model
from helpers import cli as _cli

SIZE = (64, 208)
INPUT = (32, 104)


class LeftHalfSpeed(torch.nn.Module):
    """No state; tz is a fixed linear function of the left half of the current frame, so that
    objects in the right half have no effect and IG is exact: w * x with a black baseline."""

    input_size = INPUT
    context = "none"

    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(0)
        self.w = torch.nn.Parameter(torch.rand(3, INPUT[0], INPUT[1] // 2, generator=g) / 500.0)

    def preprocess(self, images):
        return images

    def step(self, pair, state):
        cur = pair[:, 3:, :, : INPUT[1] // 2]
        tz = 0.5 + (cur * self.w).sum(dim=(1, 2, 3))
        zero = torch.zeros_like(tz)
        return torch.stack([zero, zero, tz, zero, zero, zero], 1), None


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("objects")
    write_sequence(SequenceSpec("00", 12, *SIZE, seed=3, traffic=3.0), root, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def linear_run(world):
    model = as_vo_model(LeftHalfSpeed())
    card = ModelCard(kind="python", arch="test", path=None, sha256="1" * 64, input_size=INPUT)
    seq = KittiOdometry(world).sequence("00")
    source = RenderedObjects(seq, cache=False)
    run = run_object_effects({"lin": (model, card)}, source, range(1, 12), AttributionSettings(target="tz", steps=8),
                             methods=["ig", "saliency"], max_objects=6, classes=False, progress=False)
    return model, source, run


def _cover(mask, size=INPUT):
    import cv2

    return cv2.resize(mask.astype(np.float32), (size[1], size[0]), interpolation=cv2.INTER_AREA)


def test_objects_in_the_ignored_half_have_no_effect_and_no_mass(linear_run):
    _, source, run = linear_run
    ig = run.objects[run.objects.method == "ig"]
    margin = SIZE[1] // INPUT[1]  # native pixels a map pixel spans
    right = ig[ig.x_min >= SIZE[1] // 2 + margin]
    left = ig[ig.x_max < SIZE[1] // 2 - margin]
    assert len(right) >= 3 and len(left) >= 3, "the test world must have objects on both sides"
    assert (right.effect == 0).all() and (right.mass_abs == 0).all() and (right.mass_signed == 0).all()
    assert (left.effect != 0).sum() >= 3 and (left.mass_abs > 0).sum() >= 3


def test_ig_mass_equals_the_closed_form(linear_run):
    model, source, run = linear_run
    w = model.module.w.detach().numpy()
    from avo_xai.data.frames import resize_rgb

    ig = run.objects[run.objects.method == "ig"]
    checked = 0
    for frame, g in ig.groupby("frame"):
        objs = {o.object_id: o for o in source.objects(frame)}
        cur = resize_rgb(source.sequence.load_rgb(frame), INPUT).transpose(2, 0, 1).astype(np.float64) / 255.0
        attr = np.zeros_like(cur)
        attr[:, :, : INPUT[1] // 2] = w * cur[:, :, : INPUT[1] // 2]  # IG of a linear function, black baseline
        for r in g.itertuples():
            o = objs[r.object_id]
            closed = float((attr.sum(0) * _cover(o.cur)).sum())
            assert r.mass_signed == pytest.approx(closed, abs=1e-4)
            checked += 1
    assert checked >= 10


def test_ig_ranks_the_objects_and_noise_does_not(linear_run):
    _, _, run = linear_run
    ig = run.agreement.set_index("method").loc["ig"]
    assert ig.spearman > 0.7 and ig.spearman_lo > 0 and not ig.flagged
    rng = np.random.default_rng(1)
    noisy = run.objects[run.objects.method == "ig"].copy()
    noisy["method"] = "noise"
    noisy["mass_abs"] = rng.random(len(noisy))
    scores, _ = agreement_scores(noisy)
    r = scores.iloc[0]
    assert r.spearman_lo < 0 < r.spearman_hi and r.flagged


def test_an_edited_frame_differs_only_on_the_removed_object(linear_run):
    import cv2

    _, source, _ = linear_run
    objs = source.objects(6)
    assert objs
    for obj in objs[:4]:
        prev, cur = source.without(obj)
        for edited, frame, mask in ((prev, 5, obj.prev), (cur, 6, obj.cur)):
            diff = np.any(edited != source.sequence.load_rgb(frame), axis=2)
            grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            assert diff.any() == mask.any()
            assert not (diff & ~grown).any()


def test_spearman_rows_matches_scipy():
    from scipy.stats import spearmanr

    rng = np.random.default_rng(0)
    x, y = rng.random((4, 30)), rng.random((4, 30))
    x[:, :5] = 0.5  # ties
    valid = rng.random((4, 30)) > 0.2
    rho = spearman_rows(x, y, valid)
    for k in range(4):
        assert rho[k] == pytest.approx(spearmanr(x[k, valid[k]], y[k, valid[k]]).statistic, abs=1e-12)


def test_object_masses_sum_both_frames():
    a_prev, a_cur = np.ones((3, 4, 4)), -2 * np.ones((3, 4, 4))
    cover = np.zeros((4, 4))
    cover[0, 0] = 0.5
    assert object_masses(a_prev, a_cur, cover, cover) == pytest.approx((0.5 * 3 + 0.5 * 6, 0.5 * 3 - 0.5 * 6))


def test_the_top_object_share_and_chance():
    rows = []
    for f in range(20):
        for k in range(4):
            rows.append({"model": "m", "method": "x", "frame": f, "object_id": k, "mass_abs": float(k),
                         "mass_signed": -float(k), "effect": float(k + 1)})
    scores, _ = agreement_scores(pd.DataFrame(rows))
    r = scores.iloc[0]
    assert r.top_share == 1.0 and r.chance_share == 0.25 and r.sign_agreement == 1.0 and r.n_objects == 80


def test_rendering_only_the_removed_pixels_equals_the_whole_frame(world):
    """The fast removal (only the removed objects' rays cast again) is the full render, bit for bit."""
    from avo_xai.data.synthetic.edits import SceneEdit, generated_world

    w = generated_world(KittiOdometry(world).sequence("00").seq_dir)
    frame = w.render(7)
    ids = [int(i) for i in np.unique(frame.object_id) if i > 0][:5]
    for edit in [SceneEdit("remove-object", objects=(i,)) for i in ids] + [SceneEdit("remove-class", ("car",))]:
        pixels = np.isin(frame.object_id, edit.affected(w, 7))
        assert pixels.any()
        assert np.array_equal(edit.render_over(w, 7, frame.rgb, pixels), edit.render(w, 7).rgb)


def test_the_trust_check_scores_each_method_and_flags_by_its_interval(world):
    """The agreement check of trust, at CI size: each method's spearman with its interval in
    trust.csv, and the flag set exactly where the interval holds 0."""
    from avo_xai.analyses.trust import TrustSettings, run_trust

    model = as_vo_model(LeftHalfSpeed())
    card = ModelCard(kind="python", arch="test", path=None, sha256="2" * 64, input_size=INPUT)
    seq = KittiOdometry(world).sequence("00")
    result = run_trust({"lin": (model, card)}, seq, range(1, 12), AttributionSettings(target="tz", steps=8),
                       TrustSettings(methods=("ig", "saliency"), checks=("agreement",), agreement_objects=4),
                       progress=False)
    table = pd.concat(result.rows, ignore_index=True) if isinstance(result.rows, list) else result.rows
    got = table[table.check == "agreement"].pivot_table(index="method", columns="metric", values="value")
    assert set(got.index) == {"ig", "saliency"}
    assert got.loc["ig", "spearman"] > 0.7 and got.loc["ig", "flagged"] == 0.0
    for method, r in got.iterrows():
        assert -1 <= r.spearman_lo <= r.spearman <= r.spearman_hi <= 1
        assert r.flagged == float(r.spearman_lo <= 0 <= r.spearman_hi)



@pytest.mark.slow
def test_remove_each_object_on_builtin_07_scores_three_methods(tiny_checkpoints, tmp_path, capsys):
    out = tmp_path / "each"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert _cli("counterfactual", "--seq", "07", "--frames", "100:150", "--edit", "remove-each-object", "--agreement",
                "ig,saliency,input_x_gradient", "--max-objects", "3", "--steps", "4", "--models", models,
                "--out", out) == 0, capsys.readouterr().err
    said = capsys.readouterr().out
    objects = pd.read_csv(out / "objects.csv")
    assert list(objects.columns) == ["model", "method", "frame", "object_id", "object_class", "area", "x_min", "x_max",
                                     "y_min", "y_max", "mass_abs", "mass_signed", "effect"]
    assert set(objects.method) == {"ig", "saliency", "input_x_gradient"} and set(objects.frame) == set(range(100, 150))
    assert objects.groupby(["model", "method", "frame"]).size().max() <= 3
    assert {"car", "person"} & set(objects.object_class) and "building" not in set(objects.object_class)
    effects = pd.read_csv(out / "effects.csv")
    assert {"object_id", "object_class", "object_area", "delta_trans_m", "effect"} <= set(effects.columns)
    agreement = pd.read_csv(out / "agreement.csv")
    assert len(agreement) == 6 and agreement.spearman.between(-1, 1).all()
    assert (agreement.spearman_lo <= agreement.spearman).all() and (agreement.spearman <= agreement.spearman_hi).all()
    assert len(pd.read_csv(out / "agreement_differences.csv")) == 2 * 3
    timeline = pd.read_csv(out / "class_timeline.csv")
    assert {"salient_class", "causal_class"} <= set(timeline.columns)
    assert "spearman(|mass|, |effect|)" in said
    html = (out / "report.html").read_text()
    assert "Do the maps point at what the estimate depends on?" in html and "approximate: inpainted" not in html
    assert _cli("report", "--from", out, "--out", tmp_path / "again.html") == 0, capsys.readouterr().err


def test_remove_each_object_on_real_frames_inpaints_the_mask_components(kitti_mini, tiny_checkpoints, tmp_path,
                                                                         capsys):
    """On real frames the objects are the components of the vehicle and person classes; a frame
    whose mask holds none has no rows, and the run says so."""
    import cv2

    masks = tmp_path / "masks"
    masks.mkdir()
    for f in range(16):
        label = np.full((370, 1226), 7, np.uint8)  # road
        if f not in (9, 10):  # frames 9 and 10: no object at all
            label[200:260, 100:220] = 26  # a car
            label[180:300, 900:940] = 24  # a person
        cv2.imwrite(str(masks / f"{f:06d}.png"), label)
    out = tmp_path / "real"
    assert _cli("counterfactual", "--kitti-root", kitti_mini, "--seq", "06", "--frames", "2:15", "--edit",
                "remove-each-object", "--seg-masks", masks, "--agreement", "ig,saliency", "--steps", "4", "--models",
                tiny_checkpoints["avo"], "--out", out) == 0, capsys.readouterr().err
    captured = capsys.readouterr()
    assert "the pairs ending at frames 10 (1 of 13) have no object to remove" in captured.out
    assert "approximate: inpainted" in captured.err
    objects = pd.read_csv(out / "objects.csv")
    assert 10 not in set(objects.frame) and set(objects.object_class) == {"car", "person"}
    assert "approximate: inpainted" in (out / "report.html").read_text()


def test_remove_each_object_runs_alone(tiny_checkpoints, capsys):
    from helpers import one_error_line

    assert _cli("counterfactual", "--edit", "remove-each-object", "--edit", "remove-moving", "--models",
                tiny_checkpoints["avo"]) != 0
    assert "runs alone" in one_error_line(capsys.readouterr().err)
    assert _cli("counterfactual", "--edit", "remove-moving", "--agreement", "ig", "--models",
                tiny_checkpoints["avo"]) != 0
    assert "--edit remove-each-object" in one_error_line(capsys.readouterr().err)
