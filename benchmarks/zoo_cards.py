"""Write the zoo's cards (``avo_xai/models/vonet/weights/cards.json``) after the shipped weights
change: each model's record and whether it looks at its frames, measured on built-in 07 (frames
100-140, every 10th) and on the real KITTI 06 frames of the tests (frames 5-15, every 5th), with
the state of the sequence held (the ``input_dependence`` trust check), and the ``avo-xai train``
command of every round that made it.

    python benchmarks/zoo_cards.py
"""

from __future__ import annotations

from pathlib import Path

from avo_xai.data.builtin import ensure_builtin
from avo_xai.data.kitti import KittiOdometry
from avo_xai.models.vonet import zoo
from avo_xai.training.command import training_commands
from avo_xai.trust.input_dependence import input_dependence_summary

KITTI_MINI = Path(__file__).resolve().parents[1] / "tests" / "data" / "kitti_mini"


def main() -> None:
    places = {"built-in 07": (KittiOdometry(ensure_builtin(["07"], progress=False)).sequence("07"),
                              list(range(100, 141, 10))),
              "KITTI 06": (KittiOdometry(KITTI_MINI).sequence("06"), [5, 10, 15])}
    extra = {}
    for row in zoo.entries():
        if row.get("installed"):
            model, ckpt = zoo.load(row["name"])
            extra[row["name"]] = {"input_dependence": input_dependence_summary(model, places),
                                  "training_command": training_commands(ckpt.provenance, zoo.ZOO[row["name"]])}
            print(row["name"], extra[row["name"]]["input_dependence"])
    print("wrote", zoo.write_cards(extra))


if __name__ == "__main__":
    main()
