"""Cached masks are keyed by everything they depend on (issue 22): the segmenter's weights, its
label mapping (an id2label swapped in config.json keeps the names but moves the classes) and its
image processor; a deleted or damaged cached mask is segmented again, never reused."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.labels import CITYSCAPES_LABELS
from avo_xai.models.segmenter import HFSegmenter, cached_masks

from test_segment import _save_tiny_segformer

pytest.importorskip("transformers")
FRAMES = range(2, 5)
NAMES = {0: "road", 1: "car", 2: "sky"}


@pytest.fixture()
def model(tmp_path):
    """A tiny SegFormer whose every pixel is class 1 ("car")."""
    return _save_tiny_segformer(tmp_path / "seg", NAMES, constant=1)


def _masks(kitti_mini, folder):
    return cached_masks(KittiOdometry(kitti_mini).sequence("06"), FRAMES, HFSegmenter.from_pretrained(folder),
                        progress=False)


def _values(folder) -> set[int]:
    m = cv2.imread(str(next(p for p in sorted(folder.glob("*.png")))), cv2.IMREAD_UNCHANGED)
    return set(np.unique(m).tolist())


def test_a_swapped_id2label_segments_again(model, kitti_mini, tmp_path, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    first, reused = _masks(kitti_mini, model)
    car = next(lab.id for lab in CITYSCAPES_LABELS if lab.name == "car")
    road = next(lab.id for lab in CITYSCAPES_LABELS if lab.name == "road")
    assert not reused and _values(first) == {car}
    cfg = json.loads((model / "config.json").read_text())
    cfg["id2label"] = {"0": "car", "1": "road", "2": "sky"}  # the same names, classes swapped
    cfg["label2id"] = {"car": 0, "road": 1, "sky": 2}
    (model / "config.json").write_text(json.dumps(cfg))
    second, reused = _masks(kitti_mini, model)
    assert not reused and second != first and _values(second) == {road}


def test_an_edited_processor_segments_again(model, kitti_mini, tmp_path, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    first, _ = _masks(kitti_mini, model)
    path = model / "preprocessor_config.json"
    cfg = json.loads(path.read_text())
    cfg["size"] = {"height": 32, "width": 96}
    path.write_text(json.dumps(cfg))
    second, reused = _masks(kitti_mini, model)
    assert not reused and second != first


@pytest.mark.parametrize("damage", ["deleted", "damaged", "manifest"])
def test_a_deleted_or_damaged_cached_mask_is_segmented_again(damage, model, kitti_mini, tmp_path, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    folder, _ = _masks(kitti_mini, model)
    good = {p.name: p.read_bytes() for p in folder.glob("*.png")}
    victim = sorted(folder.glob("*.png"))[1]
    if damage == "deleted":
        victim.unlink()
    elif damage == "damaged":
        victim.write_bytes(b"\x89PNG\r\n\x1a\n" + b"junk" * 10)
    else:
        (folder / "manifest.json").write_text("{")
    again, reused = _masks(kitti_mini, model)
    assert not reused and again == folder
    assert {p.name: p.read_bytes() for p in again.glob("*.png")} == good
    shutil.rmtree(again)
