"""What the user meets first (issue 22): help and listing commands answer without importing
torch, the choices they offer are the registries' names, and panel captions are wrapped to their
panel so that every number shows."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

PROBE = """
import sys
from avo_xai.cli.main import main
rc = main({argv!r})
assert rc == 0, rc
print("TORCH" if "torch" in sys.modules else "LIGHT")
"""


@pytest.mark.parametrize("argv", [["--help"], ["saliency", "--help"], ["trust", "--help"], ["zoo"], ["zoo", "--json"]])
def test_help_and_zoo_do_not_import_torch(argv):
    out = subprocess.run([sys.executable, "-c", PROBE.format(argv=argv)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "LIGHT"


def test_the_cli_choices_are_the_registries():
    from avo_xai.attribution.baselines import BASELINES
    from avo_xai.attribution.methods import METHODS
    from avo_xai.attribution.targets import TARGETS
    from avo_xai.cli._choices import BASELINE_NAMES, METHOD_NAMES, TARGET_NAMES

    assert tuple(METHODS) == METHOD_NAMES
    assert tuple(TARGETS) == TARGET_NAMES
    assert tuple(BASELINES) == BASELINE_NAMES


def test_the_zoo_cards_describe_the_shipped_weights():
    """weights/cards.json is what `avo-xai zoo` lists: it must be the weights' own record."""
    from avo_xai.cli.zoo_cmd import _cards
    from avo_xai.models.vonet import zoo

    cards = _cards()
    assert cards is not None, "weights/cards.json is missing or stale: run python benchmarks/zoo_cards.py"
    fresh = {r["name"]: r for r in zoo.entries()}
    for card in cards:
        for key in ("arch", "config", "sha256", "parameters", "metrics", "epochs", "training_data"):
            assert card[key] == fresh[card["name"]][key], key


def test_a_stale_card_falls_back_to_the_weights(tmp_path, monkeypatch):
    import json

    import avo_xai
    from avo_xai.cli import zoo_cmd

    fake = tmp_path / "avo_xai"
    (fake / "models" / "weights").mkdir(parents=True)
    (fake / "models" / "weights" / "a.pt").write_bytes(b"new weights")
    (fake / "models" / "weights" / "cards.json").write_text(json.dumps({"cards": [{"name": "a", "file": "a.pt",
                                                                                  "sha256": "0" * 64}]}))
    monkeypatch.setattr(avo_xai, "__file__", str(fake / "__init__.py"))
    assert zoo_cmd._cards() is None


def test_panel_captions_are_wrapped_to_the_panel():
    import cv2

    from avo_xai.viz.overlay import side_by_side, wrap_caption

    caption = "deepvo  (ig, trans_norm, black baseline)\nspeed 1.234 m (gt 1.250, err -0.016 m), yaw +0.013 deg (err +0.002)"
    width = 312
    lines = wrap_caption(caption, width)
    assert len(lines) >= 3 and " ".join(lines).split() == caption.split()
    for line in lines:
        assert cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] <= width - 12
    img = np.zeros((96, width, 3), np.uint8)
    panel = side_by_side([("frame 3", img), (caption, img)])
    assert panel.shape[0] == 96 + 22 * len(lines)
