"""avo-xai segment: Cityscapes label-id masks from a (tiny, randomly initialised, saved in the
test) Hugging Face SegFormer, read back by the consistency analysis."""

from __future__ import annotations

import hashlib
import json
import sys

import cv2
import numpy as np
import pandas as pd
import pytest

from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.data.labels import CITYSCAPES_LABELS
from avo_xai.data.masks import MaskFolder
from avo_xai.models.segmenter import HFSegmenter, cached_masks, cityscapes_lookup, write_masks
from avo_xai.errors import AvoXaiError, DataError

transformers = pytest.importorskip("transformers")

TRAIN = {lab.train_id: lab for lab in CITYSCAPES_LABELS if 0 <= lab.train_id < 255}
LABEL_IDS = {lab.id for lab in CITYSCAPES_LABELS if lab.id >= 0}


def _save_tiny_segformer(folder, id2label, seed=0, constant=None):
    """A two-stage SegFormer of a few thousand weights with its image processor, saved as
    save_pretrained writes it. ``constant``: a class index every pixel gets (classifier
    weights zero, one bias up), so the expected mask is known."""
    import torch
    from transformers import SegformerConfig, SegformerForSemanticSegmentation

    cfg = SegformerConfig(num_encoder_blocks=2, depths=[1, 1], sr_ratios=[4, 2], hidden_sizes=[8, 16],
                          patch_sizes=[7, 3], strides=[4, 2], num_attention_heads=[1, 1], mlp_ratios=[2, 2],
                          decoder_hidden_size=16, num_labels=len(id2label), id2label=dict(id2label),
                          label2id={v: k for k, v in id2label.items()})
    torch.manual_seed(seed)
    model = SegformerForSemanticSegmentation(cfg).eval()
    if constant is not None:
        with torch.no_grad():
            model.decode_head.classifier.weight.zero_()
            model.decode_head.classifier.bias.zero_()
            model.decode_head.classifier.bias[constant] = 5.0
    model.save_pretrained(folder)
    processor_cls = getattr(transformers, "SegformerImageProcessorPil", None) or transformers.SegformerImageProcessor
    processor_cls(size={"height": 64, "width": 192}).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def cityscapes_model(tmp_path_factory):
    """Tiny SegFormer whose 19 classes are the Cityscapes train ids, named as in Cityscapes."""
    return _save_tiny_segformer(tmp_path_factory.mktemp("segformer"), {k: lab.name for k, lab in TRAIN.items()})


@pytest.fixture(scope="module")
def foreign_model(tmp_path_factory):
    """Tiny SegFormer with a label set of its own: two names Cityscapes lacks."""
    return _save_tiny_segformer(tmp_path_factory.mktemp("foreign"), {0: "tarmac", 1: "sky_blue", 2: "Car"}, seed=1)


@pytest.fixture()
def sequence(kitti_mini):
    return KittiOdometry(kitti_mini).sequence("06")


def _cli(*args):
    return main([str(a) for a in args])


def test_names_map_to_label_ids_whatever_the_spelling():
    spelled = {k: lab.name for k, lab in TRAIN.items()}
    spelled.update({6: "Traffic_Light", 7: "traffic-sign", 17: "motorbike", 13: "CAR"})
    lut, mapping = cityscapes_lookup(spelled)
    assert [int(lut[k]) for k in sorted(TRAIN)] == [TRAIN[k].id for k in sorted(TRAIN)]
    assert mapping["motorbike"] == "motorcycle" and mapping["Traffic_Light"] == "traffic light"


def test_unknown_names_are_listed_and_a_class_map_places_them(tmp_path):
    labels = {0: "tarmac", 1: "sky_blue", 2: "car", 3: "Building"}
    with pytest.raises(DataError) as err:
        cityscapes_lookup(labels, source="segmenter X")
    msg = str(err.value)
    assert "'tarmac'" in msg and "'sky_blue'" in msg and "'car'" not in msg and "--class-map" in msg
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"tarmac": "road", "sky blue": "23"}))
    lut, mapping = cityscapes_lookup(labels, cmap)
    assert lut.tolist() == [7, 23, 26, 11] and mapping == {"tarmac": "road", "sky_blue": "sky", "car": "car",
                                                          "Building": "building"}
    cmap.write_text(json.dumps({"tarmac": "road", "sky_blue": "heaven", "lawn": "terrain"}))
    with pytest.raises(DataError, match="'lawn'"):
        cityscapes_lookup(labels, cmap)
    cmap.write_text(json.dumps({"tarmac": "road", "sky_blue": "heaven"}))
    with pytest.raises(DataError, match="heaven"):
        cityscapes_lookup(labels, cmap)


def test_unnamed_classes_as_train_ids():
    unnamed = {k: f"LABEL_{k}" for k in range(19)}
    with pytest.raises(DataError, match="cityscapes-train-ids"):
        cityscapes_lookup(unnamed)
    lut, _ = cityscapes_lookup(unnamed, "cityscapes-train-ids")
    assert lut.tolist() == [TRAIN[k].id for k in range(19)]
    with pytest.raises(DataError, match="train ids"):
        cityscapes_lookup({k: f"LABEL_{k}" for k in range(25)}, "cityscapes-train-ids")


def test_hf_segmenter_labels_every_pixel_by_the_winning_class(tmp_path):
    car = next(k for k, lab in TRAIN.items() if lab.name == "car")
    folder = _save_tiny_segformer(tmp_path / "m", {k: lab.name for k, lab in TRAIN.items()}, constant=car)
    seg = HFSegmenter.from_pretrained(folder)
    frames = np.random.default_rng(0).integers(0, 256, (2, 37, 122, 3), dtype=np.uint8)
    out = seg(frames)
    assert out.shape == (2, 37, 122) and out.dtype == np.uint8 and (out == 26).all()
    assert seg.describe()["weights_sha256"]["model.safetensors"] == \
        hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()


def test_written_masks_hold_cityscapes_ids_and_read_back(cityscapes_model, sequence, tmp_path):
    seg = HFSegmenter.from_pretrained(cityscapes_model)
    out = write_masks(sequence, range(2, 5), seg, tmp_path / "masks", batch=2, progress=False)
    assert sorted(p.name for p in out.glob("*.png")) == ["000002.png", "000003.png", "000004.png"]
    assert sorted(p.name for p in (out / "preview").glob("*.png")) == ["000002.png", "000003.png", "000004.png"]
    stored = cv2.imread(str(out / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint8 and stored.shape == (370, 1226) and set(np.unique(stored)) <= LABEL_IDS
    expected = seg(sequence.load_rgb(3)[None])[0]
    folder = MaskFolder(out, encoding="ids")
    assert folder.frames == [2, 3, 4] and np.array_equal(folder.load(3).values, expected)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == "segment" and manifest["data"]["frames"] == [2, 5]
    assert manifest["segmenter"]["id2label_to_cityscapes"]["traffic light"] == "traffic light"
    assert sum(manifest["pixel_share"].values()) == pytest.approx(1.0, abs=1e-4)


def test_a_callable_segmenter_must_return_label_ids(sequence, tmp_path):
    write_masks(sequence, [1], lambda x: np.full(x.shape[:3], 7, np.uint8), tmp_path / "ok", progress=False)
    assert (cv2.imread(str(tmp_path / "ok" / "000001.png"), cv2.IMREAD_UNCHANGED) == 7).all()
    with pytest.raises(DataError, match="not Cityscapes label ids"):  # 255: a train-id void
        write_masks(sequence, [1], lambda x: np.full(x.shape[:3], 255, np.uint8), tmp_path / "bad", progress=False)
    with pytest.raises(DataError, match="shape"):
        write_masks(sequence, [1], lambda x: np.zeros((1, 8, 8), np.uint8), tmp_path / "bad", progress=False)
    assert not (tmp_path / "bad").exists()


def test_segment_cli_and_its_errors(cityscapes_model, foreign_model, kitti_mini, tmp_path, capsys):
    out = tmp_path / "seg"
    assert _cli("segment", "--seq", "06", "--frames", "0:3", "--kitti-root", kitti_mini, "--segmenter",
                cityscapes_model, "--batch", "2", "--out", out) == 0
    assert "segmented 3 frames" in capsys.readouterr().out
    assert MaskFolder(out, encoding="ids").frames == [0, 1, 2]

    bad = tmp_path / "bad"
    assert _cli("segment", "--seq", "06", "--frames", "0:2", "--kitti-root", kitti_mini, "--segmenter",
                foreign_model, "--out", bad) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'tarmac'" in err and "'sky_blue'" in err and "--class-map" in err
    assert not bad.exists()
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"tarmac": "road", "sky_blue": "sky"}))
    assert _cli("segment", "--seq", "06", "--frames", "0:2", "--kitti-root", kitti_mini, "--segmenter",
                foreign_model, "--class-map", cmap, "--no-preview", "--out", bad) == 0
    assert set(np.unique(MaskFolder(bad, encoding="ids").load(1).values)) <= {7, 23, 26}

    (tmp_path / "empty").mkdir()
    assert _cli("segment", "--seq", "06", "--kitti-root", kitti_mini, "--segmenter", tmp_path / "empty", "--out",
                tmp_path / "x") == 1
    assert "no config.json" in capsys.readouterr().err


def test_without_transformers_the_error_names_the_extra(monkeypatch, cityscapes_model):
    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers raises ImportError
    with pytest.raises(AvoXaiError, match=r"avo-xai\[segment\]"):
        HFSegmenter.from_pretrained(cityscapes_model)


def test_consistency_segments_and_analyses_in_one_go(cityscapes_model, foreign_model, tiny_checkpoints, kitti_mini,
                                                     tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    base = ["consistency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
            tiny_checkpoints["avo"], "--steps", "4", "--no-cache"]
    out = tmp_path / "cons"
    assert _cli(*base, "--segmenter", cityscapes_model, "--out", out) == 0, capsys.readouterr().err
    cached = list((tmp_path / "cache" / "segments").iterdir())
    assert len(cached) == 1 and MaskFolder(cached[0], encoding="ids").frames == [2, 3, 4]
    table = pd.read_csv(out / "consistency.csv")
    assert set(table["frame"]) == {3, 4} and table.groupby("frame")["share"].sum().round(6).eq(1).all()
    names = {lab.name for lab in CITYSCAPES_LABELS}
    assert set(table["category"]) <= names
    assert "segmented by" in json.loads((out / "manifest.json").read_text())["data"]["masks"]
    folder, reused = cached_masks(KittiOdometry(kitti_mini).sequence("06"), range(2, 5),
                                  HFSegmenter.from_pretrained(cityscapes_model), progress=False)
    assert reused and folder == cached[0]
    assert _cli(*base, "--segmenter", foreign_model, "--out", tmp_path / "c2") == 1
    assert "--segmenter-class-map" in capsys.readouterr().err
    assert _cli(*base, "--segmenter", cityscapes_model, "--seg-masks", folder, "--out", tmp_path / "c2") == 1
    assert "--seg-masks" in capsys.readouterr().err and not (tmp_path / "c2").exists()
