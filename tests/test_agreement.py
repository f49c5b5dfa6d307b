"""Each object alone (issue 36): every object's causal effect on a re-rendered world, each
method's mass on it, and the scores that say which method agrees with the interventions."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.analyses.agreement import agreement_scores, object_masses, spearman_rows
from avo_xai.analyses.object_effects import RenderedObjects, run_object_effects
from avo_xai.attribution.engine import AttributionSettings
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.synthetic import SequenceSpec, write_sequence
from avo_xai.models.protocol import ModelCard, as_vo_model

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
    run = run_object_effects({"lin": (model, card)}, source, range(3, 11), AttributionSettings(target="tz", steps=8),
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
