"""The shipped pair looks at its frames: on the real KITTI 06 frames of the fixture, with the
state of the sequence held, neither zoo model keeps its speed for a static or a black pair, and a
reversed pair drives it backwards (issue 35). A pair that fails here makes every default map of
the toolkit explain a residue, and the saliency report says so in a banner.

The zoo still ships the first pair (v1), which does not look: the tests are expected to fail
(strict, so that they fail once a pair that looks ships and the marker must go)."""

from __future__ import annotations

import pytest

from avo_xai.data.kitti import KittiOdometry
from avo_xai.models.vonet import zoo
from avo_xai.trust.input_dependence import LOOK_THRESHOLD, flag_sentences, probe_models, summarise


#: remove when the zoo ships a pair that meets issue 35's bars
NOT_SHIPPED_YET = pytest.mark.xfail(strict=True, reason="the zoo ships the v1 pair, which does not look (issue 35)")


@pytest.fixture(scope="module")
def probes(kitti_mini):
    models = {name: zoo.load(name) for name in zoo.ZOO}
    return probe_models(models, KittiOdometry(kitti_mini).sequence("06"), range(5, 16, 5))


@NOT_SHIPPED_YET
def test_no_shipped_model_is_flagged_on_real_frames(probes):
    assert flag_sentences(probes) == []


@NOT_SHIPPED_YET
@pytest.mark.parametrize("name", list(zoo.ZOO))
def test_each_shipped_model_reads_its_motion_from_the_pair(probes, name):
    s = summarise(probes[probes.model == name])
    assert s["real_trans_m"] > 0.5  # KITTI 06 drives at about 1.25 m a frame here
    assert s["static_share"] <= LOOK_THRESHOLD and s["black_share"] <= LOOK_THRESHOLD
    assert -1.25 <= s["reversed_tz_ratio"] <= -0.75  # backwards, at about the forward speed
