"""``avo-xai trust`` end to end, its bundle, ``report --from`` on it, and ``saliency --trust``."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from avo_xai.cli.main import main
from avo_xai.stats.bootstrap import TOO_FEW_FRAMES

pytestmark = [pytest.mark.xdist_group("trust"), pytest.mark.slow]

FAST = ["--sanity-frames", "2", "--sanity-steps", "4", "--steps", "8", "--patch", "8", "--road-every", "3",
        "--curve-steps", "6", "--n-random", "2"]


@pytest.fixture(scope="module")
def trust_run(tiny_checkpoints, kitti_mini, tmp_path_factory):
    out = tmp_path_factory.mktemp("trust") / "t"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = main(["trust", "--seq", "06", "--frames", "1:5", "--kitti-root", str(kitti_mini), "--models", models,
               "--methods", "ig,saliency", *FAST, "--out", str(out)])
    assert rc == 0
    return out


def test_trust_bundle_holds_every_check(trust_run):
    t = pd.read_csv(trust_run / "trust.csv")
    assert list(t.columns) == ["model", "method", "check", "metric", "stage", "value"]
    assert set(t["method"]) == {"ig", "saliency", "-"} and t["model"].nunique() == 2  # "-": checks of the model
    checks = set(t["check"])
    assert {"coverage", "cascading_randomisation", "deletion", "insertion", "infidelity", "memory",
            "input_dependence"} <= checks
    assert set(t[t["method"] == "-"]["check"]) == {"input_dependence"}
    iv = pd.read_csv(trust_run / "intervals.csv")
    assert {"memory", "input_dependence"} <= set(iv["check"]) and {"interval", "difference"} == set(iv["kind"])
    # four frames are too few for an interval that holds its 95 % (issue 34): estimates, empty bounds, a note
    assert iv["estimate"].notna().all() and iv[["ci_low", "ci_high"]].isna().all().all()
    assert (iv["note"] == TOO_FEW_FRAMES).all()
    stages = t[(t["check"] == "cascading_randomisation") & (t["metric"] == "spearman")]
    assert stages.groupby(["model", "method"]).size().min() >= 11  # head .. conv1
    road = t[(t["check"] == "deletion") & (t["stage"] == "road")]
    assert len(road) and road["value"].notna().all()
    mem = pd.read_csv(trust_run / "memory.csv")
    assert np.allclose((mem["pair_share"] + mem["memory_share"] - 1).abs(), mem["completeness"], atol=1e-6)
    # by intervention: the change when the pair alone (the state alone) is replaced, over the same gap
    gap = mem["f_input"] - mem["f_baseline"]
    assert np.allclose(mem["pair_effect_share"], (mem["f_input"] - mem["f_pairless"]) / gap)
    assert np.allclose(mem["memory_effect_share"], (mem["f_input"] - mem["f_memoryless"]) / gap)
    cov = pd.read_csv(trust_run / "coverage.csv")
    ig = cov[cov["method"] == "ig"]
    assert np.allclose(ig["covered_share"], (ig["F(x)"] - ig["F(baseline)"]) / ig["F(x)"])
    vs = pd.read_csv(trust_run / "faithfulness_vs_random.csv")
    assert {"ci_low", "ci_high", "difference"} <= set(vs.columns)
    for png in ("sanity.png", "faithfulness.png", "memory.png", "input_dependence.png", "intervals.png"):
        assert (trust_run / png).stat().st_size > 1000
    manifest = json.loads((trust_run / "manifest.json").read_text())
    assert manifest["kind"] == "trust" and manifest["parameters"]["trust_methods"] == ["ig", "saliency"]
    html = (trust_run / "report.html").read_text()
    assert "Cascading randomisation" in html and "Memory" in html and TOO_FEW_FRAMES in html
    assert "]: no significant difference" not in html and "]: significant" not in html  # no verdict


def test_report_from_rebuilds_the_trust_report(trust_run, tmp_path):
    rc = main(["report", "--from", str(trust_run), "--out", str(tmp_path / "r.html")])
    assert rc == 0
    html = (tmp_path / "r.html").read_text()
    assert "Trust: sequence 06" in html and "deletion AUC morf" in html


def test_saliency_links_its_trust_checks(tiny_checkpoints, kitti_mini, tmp_path):
    out = tmp_path / "s"
    rc = main(["saliency", "--seq", "06", "--frames", "1:3", "--kitti-root", str(kitti_mini), "--models",
               str(tiny_checkpoints["deepvo"]), "--steps", "8", "--baseline", "static", "--map", "signed",
               "--trust", "--no-cache", "--out", str(out)])
    assert rc == 0
    assert (out / "trust" / "trust.csv").is_file() and (out / "trust" / "report.html").is_file()
    html = (out / "report.html").read_text()
    assert 'href="trust/report.html"' in html and "Trust checks" in html
    comp = pd.read_csv(out / "completeness.csv")
    assert "covered_share" in comp.columns and (comp["covered_share"] < 1).all()
    assert "blue for less" in html and "static baseline" in html


def test_trust_refuses_bad_methods_before_work(tiny_checkpoints, kitti_mini, tmp_path, capsys):
    rc = main(["trust", "--seq", "06", "--frames", "1:3", "--kitti-root", str(kitti_mini), "--models",
               str(tiny_checkpoints["avo"]), "--methods", "ig,nonsense", "--out", str(tmp_path / "x")])
    assert rc != 0 and "unknown method 'nonsense'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
