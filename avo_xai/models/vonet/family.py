"""avo-xai's own checkpoints as a model family: zoo names and checkpoint paths (the default,
no prefix)."""

from __future__ import annotations

from pathlib import Path

from avo_xai.models.registry import ModelFamily, register_family
from avo_xai.models.vonet import zoo


def _files(spec: str) -> list[Path]:
    if spec in zoo.ZOO:
        return [zoo.WEIGHTS_DIR / zoo.ZOO[spec]]
    return [Path(spec).expanduser()]


FAMILY = register_family(ModelFamily(
    name="avo-xai", prefix=None, load=zoo.load, files=_files, display=zoo.display_name,
    help="zoo names (avo, deepvo) or checkpoint paths of avo-xai train"))
