"""One seam for each way users extend (issue 23): a model family, an attribution method and a
trust check written here register and run through the CLI and the API without a change to the
package."""

from __future__ import annotations

import pandas as pd
import pytest
import torch

from avo_xai.cli.main import main
from avo_xai.models.protocol import ModelCard, as_vo_model
from avo_xai.models.registry import ModelFamily, family_for, register_family


class Brightness(torch.nn.Module):
    """Forward speed from the brightness change of the pair (no state)."""

    input_size = (32, 96)
    context = "none"

    def __init__(self, gain: float) -> None:
        super().__init__()
        self.gain = torch.nn.Parameter(torch.tensor(gain))

    def step(self, pair, state):
        tz = self.gain * ((pair[:, 3:] - pair[:, :3]) ** 2).mean(dim=(1, 2, 3)) + 0.2
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), None


def _load(spec: str):
    gain = float(spec.removeprefix("brightness:"))
    model = as_vo_model(Brightness(gain), f"brightness {gain}")
    return model, ModelCard(kind="brightness", arch="brightness", path=None, sha256=f"{gain:064.3f}"[-64:],
                            input_size=model.input_size)


@pytest.fixture
def family():
    fam = register_family(ModelFamily(name="brightness", prefix="brightness:", load=_load, files=lambda spec: [],
                                      display=lambda spec, card: spec))
    yield fam
    from avo_xai.models import registry

    registry._FAMILIES.pop("brightness", None)


def test_a_family_registered_here_runs_through_the_cli(family, kitti_mini, tmp_path, capsys):
    assert family_for("brightness:3") is family
    out = tmp_path / "sal"
    assert main(["saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", str(kitti_mini), "--models",
                 "brightness:3", "--steps", "4", "--no-cache", "--out", str(out)]) == 0, capsys.readouterr().err
    comp = pd.read_csv(out / "completeness.csv")
    assert set(comp["model"]) == {"brightness:3"} and (comp["F(x)"] > 0.2).all()


class HalfGradient:
    """A method of this test's own: half the plain gradient (a made-up rule, so that the result
    could only come from this class)."""

    name, signed, completeness, pair_map = "half_gradient", True, False, False

    def __call__(self, p):
        prev, cur = (x.clone().requires_grad_(True) for x in p.inputs)
        grads = torch.autograd.grad(p.forward(prev, cur).sum(), (prev, cur))
        return tuple(0.5 * g for g in grads)


def test_a_method_written_here_runs_in_the_engine(kitti_mini):
    from avo_xai.attribution import AttributionSettings, Method, SequenceExplainer
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack

    assert isinstance(HalfGradient(), Method)
    model, card = _load("brightness:3")
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(6), model.input_size, progress=False)
    half = SequenceExplainer(model, card, AttributionSettings(), method=HalfGradient()).explain(
        stack, range(3, 5), progress=False)
    full = SequenceExplainer(model, card, AttributionSettings(), method="saliency").explain(stack, range(3, 5),
                                                                                        progress=False)
    assert half.method == "half_gradient"
    for a, b in zip(half.frames, full.frames):
        assert abs(a.cur).sum() > 0 and torch.allclose(torch.from_numpy(a.cur), 0.5 * torch.from_numpy(b.cur))


def test_a_trust_check_written_here_runs_and_reports(family, kitti_mini, tmp_path):
    from avo_xai.analyses.trust import run_trust, write_trust
    from avo_xai.cli._common import DataSource
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.report.html import Section, table
    from avo_xai.trust import TrustCheck, TrustSettings, register_check
    from avo_xai.trust.base import CheckOutput, _CHECKS, rows

    class MeanOutput(TrustCheck):
        name, title, files = "mean_output", "Mean output", ("mean_output.csv",)

        def run(self, ctx):
            t = pd.DataFrame({"model": ctx.name, "frame": list(ctx.frames),
                              "f": [ctx.function(f).value(*ctx.images(f)) for f in ctx.frames]})
            return CheckOutput(rows=rows(ctx.name, "-", self.name, "mean", "", float(t["f"].mean())),
                               tables={"mean_output.csv": t})

        def sections(self, folder):
            t = folder.csv("mean_output.csv", required=False)
            return [Section(self.title, tables=[table(t, index=False)])] if t is not None else []

    register_check(MeanOutput())
    try:
        model, card = _load("brightness:3")
        seq = KittiOdometry(kitti_mini).sequence("06")
        trust = TrustSettings(methods=("ig",), checks=("coverage", "mean_output"))
        result = run_trust({"b": (model, card)}, seq, range(2, 5), trust=trust, progress=False)
        out = write_trust(result, tmp_path / "trust", DataSource(kitti_mini, "kitti_mini", False))
    finally:
        _CHECKS.pop("mean_output", None)
    t = pd.read_csv(out / "trust.csv")
    assert set(t["check"]) == {"coverage", "mean_output"}
    assert (pd.read_csv(out / "mean_output.csv")["f"] > 0.2).all()
    assert "Mean output" in (out / "report.html").read_text()
