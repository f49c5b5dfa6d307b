"""Label sets and segmentation-mask reading, on hand-made mask images of every format."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from avo_xai.data.labels import CITYSCAPES_LABELS, LabelSet
from avo_xai.data.masks import (
    MaskFolder,
    area_shares,
    class_masks,
    compact_frames,
    read_mask,
    resize_nearest,
)
from avo_xai.errors import DataError

# Cityscapes facts (from the cityscapesScripts table), written out independently of the code.
ROAD, SIDEWALK, BUILDING, SKY, CAR = 7, 8, 11, 23, 26
RGB_OF = {ROAD: (128, 64, 128), SIDEWALK: (244, 35, 232), BUILDING: (70, 70, 70),
          SKY: (70, 130, 180), CAR: (0, 0, 142)}
TRAIN_OF = {ROAD: 0, SIDEWALK: 1, BUILDING: 2, SKY: 10, CAR: 13}

# A 4x6 scene: sky on top, building left, car right, road below.
IDS = np.array([[SKY, SKY, SKY, SKY, SKY, SKY],
                [BUILDING, BUILDING, SKY, SKY, CAR, CAR],
                [BUILDING, BUILDING, ROAD, ROAD, CAR, CAR],
                [SIDEWALK, ROAD, ROAD, ROAD, ROAD, SIDEWALK]], dtype=np.int32)


def write_gray(path: Path, values: np.ndarray, dtype=np.uint8) -> Path:
    assert cv2.imwrite(str(path), values.astype(dtype))
    return path


def write_rgb(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb.astype(np.uint8), cv2.COLOR_RGB2BGR))
    return path


def colour_image(ids: np.ndarray, rgb_of: dict[int, tuple[int, int, int]]) -> np.ndarray:
    out = np.zeros(ids.shape + (3,), np.uint8)
    for value, rgb in rgb_of.items():
        out[ids == value] = rgb
    return out


# --- label sets --------------------------------------------------------------------------------

def test_cityscapes_table_ids_train_ids_and_colours():
    ids = sorted(lab.id for lab in CITYSCAPES_LABELS)
    assert ids == [-1] + list(range(34))
    train = sorted({lab.train_id for lab in CITYSCAPES_LABELS if lab.train_id >= 0})
    assert train == list(range(19)) + [255]
    cs = LabelSet.cityscapes_ids()
    for value, rgb in RGB_OF.items():
        assert cs.by_id[value].color == rgb
    # the classes the synthetic generator writes
    for value, name in {7: "road", 8: "sidewalk", 11: "building", 17: "pole", 21: "vegetation",
                        22: "terrain", 23: "sky", 24: "person", 26: "car", 27: "truck",
                        28: "bus"}.items():
        assert cs.name_of(value) == name
    assert cs.by_name["car"].category == "vehicle"
    assert cs.color_of("sky") == (70, 130, 180)


def test_train_id_set_is_19_classes_and_void():
    tr = LabelSet.cityscapes_train_ids()
    assert tr.values == list(range(19)) + [255]
    assert tr.name_of(0) == "road" and tr.name_of(13) == "car" and tr.name_of(18) == "bicycle"
    assert tr.by_id[255].ignore and not tr.by_id[13].ignore


def test_palette_shared_colours_read_as_the_evaluated_class():
    cs = LabelSet.cityscapes_ids()
    assert cs.value_of_color((153, 153, 153)) == 17  # pole, not polegroup
    assert cs.value_of_color((0, 0, 142)) == CAR  # car, not license plate
    assert cs.value_of_color((0, 0, 0)) == 0  # unlabeled
    with pytest.raises(DataError, match=r"\(1, 2, 3\)"):
        cs.value_of_color((1, 2, 3))


def test_unknown_value_and_name_lookups_fail_by_value():
    cs = LabelSet.cityscapes_ids()
    with pytest.raises(DataError, match="label value 99 .*cityscapes-ids"):
        cs.name_of(99)
    with pytest.raises(DataError, match="'lorry'.*known classes: unlabeled"):
        cs.color_of("lorry")


def write_class_map(path: Path, doc) -> Path:
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc), encoding="utf-8")
    return path


GOOD_MAP = {"name": "mini", "classes": [
    {"value": 0, "name": "ground", "color": [10, 200, 30]},
    {"value": 3, "name": "vehicle", "color": [250, 0, 5], "category": "dynamic"},
    {"value": 300, "name": "other"}]}


def test_class_map_reads_values_names_colours(tmp_path):
    ls = LabelSet.from_class_map(write_class_map(tmp_path / "m.json", GOOD_MAP))
    assert ls.name == "mini" and ls.values == [0, 3, 300]
    assert ls.name_of(3) == "vehicle" and ls.by_name["vehicle"].category == "dynamic"
    assert ls.by_name["ground"].category == "ground" and not ls.by_name["ground"].ignore
    assert ls.palette == {(10, 200, 30): 0, (250, 0, 5): 3}
    derived = ls.color_of("other")  # no colour given: a stable derived one
    assert derived == ls.color_of("other") and all(0 <= c <= 255 for c in derived)


@pytest.mark.parametrize("doc, message", [
    ("{not json", "not valid JSON"),
    ({"name": "x"}, '"classes" list'),
    ({"classes": []}, '"classes" list'),
    ({"classes": [{"value": 1}]}, '"name" must be'),
    ({"classes": [{"value": -2, "name": "a"}]}, "integer 0..65535"),
    ({"classes": [{"value": 1.5, "name": "a"}]}, "integer 0..65535"),
    ({"classes": [{"value": 1, "name": "a"}, {"value": 1, "name": "b"}]}, "value 1 appears"),
    ({"classes": [{"value": 1, "name": "a"}, {"value": 2, "name": "a"}]}, "'a' appears"),
    ({"classes": [{"value": 1, "name": "a", "color": [1, 2]}]}, r"\[R, G, B\]"),
    ({"classes": [{"value": 1, "name": "a", "color": [1, 2, 3]},
                  {"value": 2, "name": "b", "color": [1, 2, 3]}]}, "share colour"),
])
def test_bad_class_map_is_one_line_naming_the_file(tmp_path, doc, message):
    path = write_class_map(tmp_path / "bad_map.json", doc)
    with pytest.raises(DataError, match=message) as info:
        LabelSet.from_class_map(path)
    assert "bad_map.json" in str(info.value) and "\n" not in str(info.value)


def test_missing_class_map(tmp_path):
    with pytest.raises(DataError, match="nope.json does not exist"):
        LabelSet.from_class_map(tmp_path / "nope.json")


# --- read_mask ---------------------------------------------------------------------------------

def test_label_id_mask_round_trip(tmp_path):
    path = write_gray(tmp_path / "000000.png", IDS)
    values = read_mask(path)
    assert values.dtype == np.int32 and values.shape == (4, 6)
    np.testing.assert_array_equal(values, IDS)
    np.testing.assert_array_equal(read_mask(path, encoding="ids"), IDS)


def test_sixteen_bit_mask_with_class_map(tmp_path):
    ls = LabelSet.from_class_map(write_class_map(tmp_path / "m.json", GOOD_MAP))
    values = np.array([[0, 3], [300, 0]])
    path = write_gray(tmp_path / "a.png", values, np.uint16)
    np.testing.assert_array_equal(read_mask(path, ls), values)


def test_train_id_mask(tmp_path):
    train = np.vectorize(TRAIN_OF.get)(IDS)
    train[0, 0] = 255
    path = write_gray(tmp_path / "t.png", train)
    values = read_mask(path, encoding="train_ids")
    np.testing.assert_array_equal(values, train)
    names = LabelSet.cityscapes_train_ids()
    assert names.name_of(values[3, 1]) == "road" and names.name_of(values[1, 4]) == "car"
    # read as label ids it is refused, by value, with a hint to use train ids
    with pytest.raises(DataError, match=r"\[255\] unknown to cityscapes-ids.*train_ids"):
        read_mask(path)


def test_palette_mask_is_decoded_in_rgb_order(tmp_path):
    path = write_rgb(tmp_path / "c.png", colour_image(IDS, RGB_OF))
    np.testing.assert_array_equal(read_mask(path), IDS)  # auto: colour -> palette
    np.testing.assert_array_equal(read_mask(path, encoding="palette"), IDS)
    # the car colour (0, 0, 142) is not symmetric: a BGR mix-up would not read as car
    assert read_mask(path)[1, 4] == CAR


def test_rgba_palette_mask(tmp_path):
    rgba = np.dstack([colour_image(IDS, RGB_OF), np.full(IDS.shape, 255, np.uint8)])
    path = tmp_path / "rgba.png"
    assert cv2.imwrite(str(path), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    np.testing.assert_array_equal(read_mask(path), IDS)


def test_palette_mask_with_train_id_set_and_class_map(tmp_path):
    path = write_rgb(tmp_path / "c.png", colour_image(IDS, RGB_OF))
    expected_train = np.vectorize(TRAIN_OF.get)(IDS)
    tr = LabelSet.cityscapes_train_ids()
    np.testing.assert_array_equal(read_mask(path, tr, "palette"), expected_train)
    ls = LabelSet.from_class_map(write_class_map(tmp_path / "m.json", GOOD_MAP))
    pattern = np.array([[0, 3, 3], [0, 0, 3]])
    cpath = write_rgb(tmp_path / "mini.png", colour_image(pattern, {0: (10, 200, 30),
                                                                    3: (250, 0, 5)}))
    np.testing.assert_array_equal(read_mask(cpath, ls), pattern)


def test_unknown_colours_reported_by_rgb(tmp_path):
    rgb = colour_image(IDS, RGB_OF)
    rgb[0, 0] = (1, 2, 3)
    rgb[3, 5] = (9, 9, 9)
    path = write_rgb(tmp_path / "c.png", rgb)
    with pytest.raises(DataError, match=r"c\.png holds colours \(1, 2, 3\), \(9, 9, 9\)"):
        read_mask(path)


def test_unknown_label_values_reported_by_value(tmp_path):
    bad = IDS.copy()
    bad[0, 0], bad[2, 3] = 200, 34
    path = write_gray(tmp_path / "f.png", bad)
    with pytest.raises(DataError) as info:
        read_mask(path)
    msg = str(info.value)
    assert "f.png holds label values [34, 200] unknown to cityscapes-ids" in msg
    assert "--class-map" in msg and "train_ids" not in msg


def test_wrong_encoding_for_the_channel_count(tmp_path):
    gray = write_gray(tmp_path / "g.png", IDS)
    colour = write_rgb(tmp_path / "c.png", colour_image(IDS, RGB_OF))
    with pytest.raises(DataError, match="g.png is single-channel"):
        read_mask(gray, encoding="palette")
    with pytest.raises(DataError, match="c.png is a colour image"):
        read_mask(colour, encoding="ids")
    # a gray image saved as three equal channels is fine as ids
    gray3 = write_rgb(tmp_path / "g3.png", np.dstack([IDS] * 3))
    np.testing.assert_array_equal(read_mask(gray3, encoding="ids"), IDS)
    with pytest.raises(ValueError, match="encoding"):
        read_mask(gray, encoding="labels")


def test_unreadable_and_missing_mask_name_the_file(tmp_path):
    junk = tmp_path / "000007.png"
    junk.write_bytes(b"this is not a png")
    with pytest.raises(DataError, match="000007.png cannot be read"):
        read_mask(junk)
    with pytest.raises(DataError, match="gone.png does not exist"):
        read_mask(tmp_path / "gone.png")


# --- resizing ----------------------------------------------------------------------------------

def test_nearest_upsample_by_two_replicates_each_pixel():
    up = resize_nearest(IDS, (8, 12))
    np.testing.assert_array_equal(up, np.repeat(np.repeat(IDS, 2, axis=0), 2, axis=1))


def test_nearest_resize_keeps_only_existing_labels():
    rng = np.random.default_rng(0)
    mask = rng.choice([ROAD, CAR, SKY], size=(37, 53))
    for size in [(10, 17), (74, 106), (50, 20)]:
        out = resize_nearest(mask, size)
        assert out.shape == size
        assert set(np.unique(out)) <= {ROAD, CAR, SKY}


def test_nearest_downsample_samples_pixel_centres():
    mask = np.arange(36).reshape(6, 6)
    # pixel centres of a 3x3 grid over 6x6 fall on rows/columns 1, 3, 5
    np.testing.assert_array_equal(resize_nearest(mask, (3, 3)), mask[1::2, 1::2])


# --- folders -----------------------------------------------------------------------------------

def make_folder(tmp_path: Path, frames) -> Path:
    folder = tmp_path / "masks"
    folder.mkdir()
    for f in frames:
        write_gray(folder / f"{f:06d}.png", IDS)
    return folder


def test_folder_matches_kitti_indices_and_resizes(tmp_path):
    folder = make_folder(tmp_path, [100, 101, 102])
    masks = MaskFolder(folder)
    assert masks.frames == [100, 101, 102]
    assert masks.path_for(101).name == "000101.png"
    assert masks.class_names()[:3] == ["unlabeled", "ego vehicle", "rectification border"]
    same = masks.load(100)
    assert not same.resized and same.source_size == (4, 6)
    np.testing.assert_array_equal(same.values, IDS)
    big = masks.load(np.int64(102), size=(8, 12))
    assert big.resized and big.source_size == (4, 6) and big.values.shape == (8, 12)
    assert big.values[3, 9] == CAR  # source pixel (1, 4)
    masks.require(range(100, 103))


def test_folder_missing_frames_listed_compactly(tmp_path):
    folder = make_folder(tmp_path, [100, 101, 102, 106, 107, 108, 109, 111])
    masks = MaskFolder(folder)
    with pytest.raises(DataError) as info:
        masks.require(range(100, 112))
    msg = str(info.value)
    assert "lacks masks for 4 of 12 frames: 000103-000105, 000110;" in msg
    with pytest.raises(DataError, match="no mask for frame 000050"):
        masks.load(50)


def test_compact_frames_truncates_long_lists():
    assert compact_frames([5, 3, 4, 9]) == "000003-000005, 000009"
    text = compact_frames(list(range(0, 40, 2)))
    assert text.startswith("000000, 000002") and text.endswith("(10 more)")


def test_folder_matches_by_stem(tmp_path):
    folder = tmp_path / "masks"
    folder.mkdir()
    write_rgb(folder / "kitti06-12-color.png", colour_image(IDS, RGB_OF))
    write_rgb(folder / "kitti06-13-color.png", colour_image(IDS[::-1], RGB_OF))
    (folder / "notes.txt").write_text("ignored")
    masks = MaskFolder(folder)
    assert masks.stems == ["kitti06-12-color", "kitti06-13-color"] and masks.frames == []
    np.testing.assert_array_equal(masks.load("kitti06-13-color").values, IDS[::-1])
    assert masks.encoding == "palette"
    with pytest.raises(DataError, match="lacks masks for 1 of 2 frames: kitti06-14-color"):
        masks.require(["kitti06-12-color", "kitti06-14-color"])


def test_folder_problems(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        MaskFolder(tmp_path / "absent")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="holds no .png files"):
        MaskFolder(empty)
    dup = tmp_path / "dup"
    dup.mkdir()
    write_gray(dup / "000012.png", IDS)
    write_gray(dup / "12.png", IDS)
    with pytest.raises(DataError, match="are both frame 12"):
        MaskFolder(dup)


def test_folder_with_class_map_reports_unknown_values(tmp_path):
    ls = LabelSet.from_class_map(write_class_map(tmp_path / "m.json", GOOD_MAP))
    folder = tmp_path / "masks"
    folder.mkdir()
    write_gray(folder / "000000.png", np.array([[0, 3], [3, 7]]))
    masks = MaskFolder(folder, label_set=ls)
    assert masks.class_names() == ["ground", "vehicle", "other"]
    with pytest.raises(DataError, match=r"000000.png holds label values \[7\] unknown to mini"):
        masks.load(0)


# --- per-class views ---------------------------------------------------------------------------

def test_class_masks_only_present_classes():
    cs = LabelSet.cityscapes_ids()
    masks = class_masks(IDS, cs)
    assert list(masks) == ["road", "sidewalk", "building", "sky", "car"]  # table order
    assert masks["car"].dtype == bool and masks["car"].sum() == 4
    np.testing.assert_array_equal(masks["sidewalk"], IDS == SIDEWALK)
    total = sum(m.astype(int) for m in masks.values())
    assert (total == 1).all()


def test_area_shares_by_pixel_count():
    cs = LabelSet.cityscapes_ids()
    shares = area_shares(IDS, cs)  # 24 pixels: sky 8, building 4, car 4, road 6, sidewalk 2
    assert shares == pytest.approx({"sky": 8 / 24, "building": 4 / 24, "car": 4 / 24,
                                    "road": 6 / 24, "sidewalk": 2 / 24})
    named = area_shares(IDS, cs, ["car", "truck"])
    assert named == pytest.approx({"car": 4 / 24, "truck": 0.0})
    with pytest.raises(DataError, match="'lorry'"):
        area_shares(IDS, cs, ["lorry"])
