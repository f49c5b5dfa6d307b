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
    from avo_xai.training.command import training_commands

    cards = _cards()
    assert cards is not None, "weights/cards.json is missing or stale: run python benchmarks/zoo_cards.py"
    fresh = {r["name"]: r for r in zoo.entries()}
    for card in cards:
        for key in ("arch", "config", "sha256", "parameters", "metrics", "epochs", "training_data",
                    "training_minutes_per_round"):
            assert card[key] == fresh[card["name"]][key], key
        assert card["training_command"] == training_commands(zoo.load(card["name"])[1].provenance,
                                                             zoo.ZOO[card["name"]])


def test_the_shipped_pair_was_trained_by_one_recipe():
    """Both cards give the command of every round, and the two differ only in the model, so that
    the paper's comparison of AVO and DeepVO is fair and the pair can be trained again."""
    import re

    from avo_xai.cli.zoo_cmd import _cards

    cards = {c["name"]: c for c in _cards()}
    recipes = {}
    for name, card in cards.items():
        commands = card["training_command"]
        assert commands and all(c.startswith(f"avo-xai train --model {card['arch']} ") for c in commands)
        assert len(card["training_minutes_per_round"]) == len(commands)
        assert all(m > 0 for m in card["training_minutes_per_round"])
        recipes[name] = [re.sub(rf"(?<![\w-]){card['arch']}(?![\w])", "MODEL", c.removeprefix("avo-xai train "))
                         for c in commands]
    assert recipes["avo"] == recipes["deepvo"]


def test_training_command_rebuilds_every_setting():
    """The command rebuilt from a run's stored settings parses back to the same settings."""
    import shlex

    from avo_xai.models.vonet.config import get_config
    from avo_xai.training.command import training_command
    from avo_xai.training.trainer import TrainSettings

    settings = TrainSettings(arch="deepvo", config=get_config("small"), train_seqs=("00", "02"),
                             data_root="/c/builtin/v4-seed2026-128x416", data_label="built-in",
                             extra_roots=("/c/builtin/v4-seed2027-128x416", "/c/builtin/v4-seed2029-traffic2.5-128x416"),
                             epochs=7, lr=5e-5, lr_decay=True, flip=0.5, static_views=0.8, skip=0.25,
                             init="w/deepvo-v1.pt", threads=1, seed=41)
    args = shlex.split(training_command(settings.to_dict(), out="r/deepvo.pt"))
    flags = {"--lr-decay"}
    opts = {a: args[i + 1] for i, a in enumerate(args) if a.startswith("--") and a not in flags}
    assert args[:4] == ["avo-xai", "train", "--model", "deepvo"]
    assert opts["--extra-seeds"] == "2027,2029x2.5" and "--kitti-root" not in opts
    assert opts["--epochs"] == "7" and float(opts["--lr"]) == 5e-5 and opts["--static-views"] == "0.8"
    assert opts["--skip"] == "0.25" and opts["--init"] == "w/deepvo-v1.pt" and opts["--seed"] == "41"
    assert "--lr-decay" in args and args[-2:] == ["--out", "r/deepvo.pt"]
    real = shlex.split(training_command({**settings.to_dict(), "data_root": "/data/kitti", "extra_roots": []}))
    assert real[real.index("--kitti-root") + 1] == "/data/kitti" and "--extra-seeds" not in real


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
