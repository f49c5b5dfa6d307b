"""``avo-xai report --from`` on folders damaged in ways the report can do without (issue 34): an
all-NaN effects.csv or lag table, a missing frames/ folder, edited frames that are not PNG images
or are missing, a missing intervals.csv. The report is written, each damaged part is one warning
line naming its file, and the page says the same at its top; a sound folder gives no warning."""

from __future__ import annotations

import html
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry

KEYS = ("model", "frame", "edit", "context", "lag", "statistic")


@pytest.fixture(scope="module")
def counterfactual_run(kitti_mini, tiny_checkpoints, tmp_path_factory) -> Path:
    """A real counterfactual folder: frames 3:5 of KITTI 06 with a "car" box inpainted away."""
    root = tmp_path_factory.mktemp("damaged-cf")
    seq = KittiOdometry(kitti_mini).sequence("06")
    h, w = seq.image_size
    masks = root / "masks"
    masks.mkdir()
    for t in range(0, 6):  # a car (Cityscapes id 26) on road (7), sliding right
        m = np.full((h, w), 7, np.uint8)
        m[200:300, 300 + 20 * t: 500 + 20 * t] = 26
        cv2.imwrite(str(masks / f"{t:06d}.png"), m)
    out = root / "cf"
    assert main(["counterfactual", "--seq", "06", "--frames", "3:5", "--kitti-root", str(kitti_mini), "--edit",
                 "remove-class:car", "--seg-masks", str(masks), "--models", str(tiny_checkpoints["avo"]),
                 "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def lags_run(kitti_mini, tiny_checkpoints, tmp_path_factory) -> Path:
    """A real trust folder of the lag check (one lag, two frames, few steps)."""
    out = tmp_path_factory.mktemp("damaged-trust") / "trust"
    assert main(["trust", "--lags", "1", "--seq", "06", "--frames", "4:6", "--kitti-root", str(kitti_mini),
                 "--models", str(tiny_checkpoints["avo"]), "--methods", "ig", "--checks", "lags", "--steps", "4",
                 "--out", str(out)]) == 0
    return out


def _nan_values(path: Path, keys: bool = True) -> None:
    """Every measured value of a table NaN (``keys``: model, frame, ... kept; else every value)."""
    df = pd.read_csv(path)
    for c in df.columns:
        if not (keys and c in KEYS):
            df[c] = np.nan
    df.to_csv(path, index=False)


def _edited(folder: Path) -> Path:
    return folder / "frames" / "remove-class-car"


# case -> (the folder it damages, the damage, the files the warnings name, a heading the page still shows)
CASES = {
    "effects_nan": ("cf", lambda f: _nan_values(f / "effects.csv"), ["effects.csv"], "Counterfactual: remove-class:car"),
    "effects_every_value_nan": ("cf", lambda f: _nan_values(f / "effects.csv", keys=False), ["effects.csv"],
                                "Counterfactual: remove-class:car"),
    "frames_folder_missing": ("cf", lambda f: shutil.rmtree(f / "frames"), ["frames"], "Frame by frame"),
    "edited_frame_not_an_image": ("cf", lambda f: (_edited(f) / "000004.png").write_text("not a picture"),
                                  ["frames/remove-class-car/000004.png"], "Frame by frame"),
    "edited_frame_missing": ("cf", lambda f: (_edited(f) / "000003.png").unlink(),
                             ["frames/remove-class-car/000003.png"], "Frame by frame"),
    "lag_tables_nan": ("trust", lambda f: [_nan_values(f / n) for n in ("lags.csv", "lags_summary.csv")],
                       ["lags.csv", "lags_summary.csv"], "Memory by frame"),
    "intervals_missing": ("trust", lambda f: (f / "intervals.csv").unlink(), ["intervals.csv"], "Memory by frame"),
}


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("avo-xai: warning:")]


@pytest.mark.parametrize("case", list(CASES))
def test_a_damaged_part_is_a_warning_and_a_notice_and_the_rest_is_written(case, counterfactual_run, lags_run,
                                                                          tmp_path, capsys):
    which, damage, files, heading = CASES[case]
    folder = Path(shutil.copytree(counterfactual_run if which == "cf" else lags_run, tmp_path / which))
    damage(folder)
    capsys.readouterr()
    page = tmp_path / "report.html"
    assert main(["report", "--from", str(folder), "--out", str(page)]) == 0, capsys.readouterr().err
    said = _warnings(capsys.readouterr().err)
    assert len(said) == len(files), said  # one line each damaged part
    text = page.read_text()
    for line, name in zip(said, files):
        assert f"{folder / name} " in line + " "  # the line names the file
        sentence = line.removeprefix("avo-xai: warning: ")
        assert f'<div class="banner" role="alert">{html.escape(sentence)}</div>' in text
    assert heading in text  # the rest of the folder's report


def test_sound_folders_give_no_warning(counterfactual_run, lags_run, kitti_mini, tiny_checkpoints, tmp_path, capsys):
    """Sound folders, one with tables NaN by right: the KITTI segment errors of a path shorter
    than 100 m (an evaluation of the 16 frames of kitti_mini)."""
    evaluation = tmp_path / "eval"
    assert main(["evaluate", "--seq", "06", "--models", str(tiny_checkpoints["avo"]), "--kitti-root", str(kitti_mini),
                 "--out", str(evaluation)]) == 0
    assert pd.read_csv(evaluation / "t_rel_percent.csv").drop(columns="seq").isna().all().all()
    capsys.readouterr()
    page = tmp_path / "report.html"
    assert main(["report", "--from", str(counterfactual_run), str(lags_run), str(evaluation), "--out", str(page)]) == 0
    assert _warnings(capsys.readouterr().err) == []
    assert 'class="banner"' not in page.read_text()


def test_png_sheets_of_a_table_of_nothing_are_written_with_the_warning(counterfactual_run, tmp_path, capsys):
    """Before issue 34 an effects.csv of nothing but NaN stopped the report ("cannot convert
    float NaN to integer"); the sheets are written, with the one warning and nothing else."""
    folder = Path(shutil.copytree(counterfactual_run, tmp_path / "cf"))
    _nan_values(folder / "effects.csv", keys=False)
    capsys.readouterr()
    out = tmp_path / "sheets"
    assert main(["report", "--from", str(folder), "--out", str(out), "--format", "png"]) == 0
    err = capsys.readouterr().err
    assert _warnings(err) == [f"avo-xai: warning: {folder / 'effects.csv'} holds no numbers (every value is NaN), so "
                              "the report shows n/a where it reads it; rerun the command that wrote the folder"]
    assert len(err.strip().splitlines()) == 1
    assert list(out.glob("*.png"))
