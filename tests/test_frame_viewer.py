"""The report's frame viewer (python level): built from frames.json (a folder without one is
incomplete); damaged frames.json is a one-line error; panels embedded or referenced by the budget;
banners, frame links and the prediction section in the page. The browser side is in
test_report_browser.py."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import shutil
from pathlib import Path
from urllib.parse import unquote

import cv2
import numpy as np
import pandas as pd
import pytest

from avo_xai.cli.main import main
from avo_xai.errors import ResultError
from avo_xai.report import frame_viewer
from avo_xai.report.frame_viewer import embedded_size, read_frame_index, viewer_section
from avo_xai.report.html import render_page, render_report
from avo_xai.report.sections import sections

FRAMES = list(range(3, 8))
BANNER = "avo was trained on built-in synthetic data only; on this data it <b>estimates</b> 0.58 m a frame"


def saliency_run(tiny_checkpoints, kitti_mini, out: Path) -> Path:
    """A real saliency result of frames 3:8 of KITTI 06 by the CLI (tiny models, 4 steps)."""
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    rc = main(["saliency", "--seq", "06", "--frames", "3:8", "--kitti-root", str(kitti_mini), "--models", models,
               "--steps", "4", "--no-cache", "--out", str(out)])
    assert rc == 0
    return out


def _write(path: Path, text: str) -> None:
    """Replace a file of a hard-linked copy without touching the original."""
    path.unlink(missing_ok=True)
    path.write_text(text)


def copy_result(folder: Path, to: Path) -> Path:
    """A cheap copy of a result folder (hard links; change files only through :func:`_write`)."""
    return Path(shutil.copytree(folder, to, copy_function=os.link))


def add_viewer_files(folder: Path) -> Path:
    """What the streaming writer adds (frames.json, signed panels, prediction.csv, banners),
    written here until it does: the signed panels are the inverted magnitude panels, so that the
    two maps differ visibly."""
    m = json.loads((folder / "manifest.json").read_text())
    (folder / "panels-signed").mkdir(exist_ok=True)
    for t in FRAMES:
        img = cv2.imread(str(folder / "panels" / f"{t:06d}.png"))
        (folder / "panels-signed" / f"{t:06d}.png").unlink(missing_ok=True)
        assert cv2.imwrite(str(folder / "panels-signed" / f"{t:06d}.png"), 255 - img)
    _write(folder / "frames.json", json.dumps({
        "frames": FRAMES, "models": m["models"], "default_map": "combined",
        "maps": {"combined": "panels/{frame:06d}.png", "signed": "panels-signed/{frame:06d}.png"}}))
    rows = []
    for k, model in enumerate(m["models"]):
        for t in FRAMES:
            est, gt = 0.5 + 0.013 * t * (k + 1), 1.04 - 0.01 * t
            rows.append({"model": model, "frame": t, "est_speed_m": est, "gt_speed_m": gt, "speed_error_m": est - gt,
                         "est_yaw_rate_deg": 0.1 * t, "gt_yaw_rate_deg": 0.2, "yaw_error_deg": 0.1 * t - 0.2,
                         "trans_error_m": abs(est - gt), "rot_error_deg": 0.05 * t})
    _write(folder / "prediction.csv", pd.DataFrame(rows).to_csv(index=False))
    m["banners"] = [BANNER]
    _write(folder / "manifest.json", json.dumps(m))
    return folder


@pytest.fixture(scope="module")
def plain(tiny_checkpoints, kitti_mini, tmp_path_factory) -> Path:
    return saliency_run(tiny_checkpoints, kitti_mini, tmp_path_factory.mktemp("viewer") / "sal")


@pytest.fixture()
def full(plain, tmp_path) -> Path:
    return add_viewer_files(copy_result(plain, tmp_path / "full"))


def _decode(uri: str) -> np.ndarray:
    head, payload = uri.split(",", 1)
    assert head == "data:image/jpeg;base64"
    img = cv2.imdecode(np.frombuffer(base64.b64decode(payload), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def test_viewer_embeds_every_frame_of_every_map_with_its_rows(full):
    s = viewer_section(full, embed=True, progress=False)
    data = s.viewer.data
    assert data["frames"] == FRAMES and data["embedded"] is True
    assert data["default_map"] == "combined" and data["map_order"] == ["combined", "signed"]
    assert data["maps"]["signed"]["label"] == "signed" and data["maps"]["combined"]["label"] == "magnitude"
    for name, sub in (("combined", "panels"), ("signed", "panels-signed")):
        srcs = data["maps"][name]["srcs"]
        assert len(srcs) == len(FRAMES)
        png = cv2.imread(str(full / sub / f"{FRAMES[2]:06d}.png"))
        jpg = _decode(srcs[2])
        width = min(png.shape[1], frame_viewer.EMBED_MAX_WIDTH)
        assert jpg.shape[1] == width and abs(jpg.shape[0] - png.shape[0] * width / png.shape[1]) <= 1
        small = cv2.resize(png, jpg.shape[1::-1], interpolation=cv2.INTER_AREA).astype(float)
        assert np.abs(jpg.astype(float) - small).mean() < 6  # the same panel, shrunk and JPEG-compressed
        assert np.abs(jpg.astype(float) - 255 + small).mean() > 30  # and not the other map's
    # the current-frame table: each model's completeness and prediction values of that frame
    comp, pred = pd.read_csv(full / "completeness.csv"), pd.read_csv(full / "prediction.csv")
    cols = data["columns"]
    assert cols[0] == "model" and {"completeness", "est_speed_m", "speed_error_m"} <= set(cols)
    rows = data["rows"][str(FRAMES[1])]
    assert sorted(r[0] for r in rows) == sorted(comp["model"].unique())
    for r in rows:
        c = comp[(comp["model"] == r[0]) & (comp["frame"] == FRAMES[1])].iloc[0]
        p = pred[(pred["model"] == r[0]) & (pred["frame"] == FRAMES[1])].iloc[0]
        assert r[cols.index("completeness")] == f"{c['completeness']:.4g}"
        assert r[cols.index("speed_error_m")] == f"{p['speed_error_m']:.4g}"


def test_reference_mode_points_at_the_panel_files(full, tmp_path):
    data = viewer_section(full, embed=False, progress=False).viewer.data
    assert data["embedded"] is False
    assert data["maps"]["signed"]["srcs"][0] == "panels-signed/000003.png"
    for name, entry in data["maps"].items():
        assert len(entry["srcs"]) == len(FRAMES)
        for t, src in zip(FRAMES, entry["srcs"]):
            assert (full / unquote(src)).resolve() == read_frame_index(full).panel(full, name, t).resolve()
    # a report written elsewhere gets paths relative to where it lies
    away = tmp_path / "elsewhere" / "deeper"
    away.mkdir(parents=True)
    src = viewer_section(full, embed=False, report_dir=away, progress=False).viewer.data["maps"]["combined"]["srcs"][4]
    assert src.startswith("../../") and (away / unquote(src)).resolve() == (full / "panels" / "000007.png").resolve()


def test_embedding_switches_to_files_past_the_byte_budget(full):
    only_two = {"frames": FRAMES[:2], "maps": {"signed": "panels-signed/{frame:06d}.png"}}  # two panels: fast
    _write(full / "frames.json", json.dumps(only_two))
    size = embedded_size(full)
    assert size > 0
    assert viewer_section(full, budget=size, progress=False).viewer.data["embedded"] is True
    assert viewer_section(full, budget=size - 1, progress=False).viewer.data["embedded"] is False
    assert viewer_section(full, embed=True, budget=0, progress=False).viewer.data["embedded"] is True
    assert viewer_section(full, progress=False).viewer.data["embedded"] is True  # a short run stands alone


def _no_embedding(monkeypatch) -> None:
    """Panels referenced, not embedded: the tests of the rest of the page need no JPEG work."""
    monkeypatch.setattr(frame_viewer, "EMBED_BUDGET", 0)


def test_a_folder_without_frames_json_is_incomplete(plain, tmp_path):
    old = copy_result(plain, tmp_path / "old")
    (old / "frames.json").unlink()
    with pytest.raises(ResultError, match="frames.json is missing"):
        read_frame_index(old)


@pytest.mark.parametrize("content, message", [
    ("{not json", "is not valid JSON"),
    ("[3, 4]", "holds a JSON list"),
    ('{"frames": [], "maps": {"combined": "panels/{frame:06d}.png"}}', "no 'frames' list"),
    ('{"frames": ["3"], "maps": {"combined": "panels/{frame:06d}.png"}}', "no 'frames' list"),
    ('{"frames": [true], "maps": {"combined": "panels/{frame:06d}.png"}}', "no 'frames' list"),
    ('{"frames": [3, 3], "maps": {"combined": "panels/{frame:06d}.png"}}', "twice"),
    ('{"frames": [3], "models": "avo", "maps": {"combined": "panels/{frame:06d}.png"}}', "'models'"),
    ('{"frames": [3], "maps": {}}', "no 'maps'"),
    ('{"frames": [3], "maps": {"combined": "../panels/{frame:06d}.png"}}', "leaves the result folder"),
    ('{"frames": [3], "maps": {"combined": "/tmp/{frame:06d}.png"}}', "leaves the result folder"),
    ('{"frames": [3], "maps": {"combined": "panels/000003.png"}}', "without a {frame} field"),
    ('{"frames": [3], "maps": {"combined": "panels/{frame:q}.png"}}', "does not format"),
    ('{"frames": [3], "maps": {"combined": "panels/{frame:06d}.png"}, "default_map": "signed"}', "default map"),
    ('{"frames": [3, 99], "maps": {"combined": "panels/{frame:06d}.png"}}', "000099.png is missing"),
])
def test_damaged_frames_json_is_one_line_naming_the_file(plain, tmp_path, content, message):
    bad = copy_result(plain, tmp_path / "bad")
    _write(bad / "frames.json", content)
    with pytest.raises(ResultError) as err:
        read_frame_index(bad)
    text = str(err.value)
    assert message in text and "\n" not in text and "rerun" in text
    assert str(bad / ("panels/000099.png" if "99" in message else "frames.json")) in text


def test_damaged_frames_json_stops_the_report_before_it_is_written(plain, tmp_path):
    bad = copy_result(plain, tmp_path / "bad")
    _write(bad / "frames.json", '{"frames": [3], "maps": {"combined": "../{frame}.png"}}')
    target = tmp_path / "report.html"
    with pytest.raises(ResultError, match=re.escape(str(bad / "frames.json"))):
        render_report(target, "bad", sections(bad))
    assert not target.exists()


def test_bad_banners_entry_is_one_line(plain, tmp_path):
    bad = copy_result(plain, tmp_path / "bad")
    m = json.loads((bad / "manifest.json").read_text())
    m["banners"] = "not a list"
    _write(bad / "manifest.json", json.dumps(m))
    with pytest.raises(ResultError, match="'banners' entry"):
        sections(bad)


def test_report_page_banner_links_prediction_and_safe_script(full, monkeypatch):
    _no_embedding(monkeypatch)
    evil = "x</script><script>alert(1)</script>"
    pred = pd.read_csv(full / "prediction.csv")
    pred.loc[pred.index[-1], "model"] = evil  # a name from the data must stay text
    _write(full / "prediction.csv", pred.to_csv(index=False))
    page = render_page("t", sections(full))
    # the banner first, escaped, once
    assert page.count('class="banner"') == 1
    assert page.index('class="banner"') < page.index("<section>")
    assert "it &lt;b&gt;estimates&lt;/b&gt; 0.58" in page and "<b>estimates" not in page
    # every frame of the per-frame tables links to the viewer
    for t in FRAMES:
        assert f'<a href="#frame-{t}">{t}</a>' in page
    # the prediction section: error timeline and per-model summary with the worst frame linked
    assert "Prediction" in page and "speed estimate against the ground truth" in page
    worst = {m: int(g.loc[g["speed_error_m"].abs().idxmax(), "frame"]) for m, g in pred.groupby("model")}
    summary = re.search(r"per model</div>\s*<div class=\"table-scroll\">(.*?)</table>", page, re.S).group(1)
    for t in set(worst.values()):
        assert f'<a href="#frame-{t}">{t}</a>' in summary
    # nothing from the data breaks out of the JSON element; the one script is the viewer's,
    # allowed by its hash in the Content-Security-Policy
    assert "<script>alert(1)" not in page
    assert page.count("<script") == 2 and page.count('<script type="application/json"') == 1
    script = re.search(r"<script>(.*?)</script>", page, re.S).group(1)
    digest = base64.b64encode(hashlib.sha256(script.encode()).digest()).decode()
    assert f"script-src 'sha256-{digest}'" in page
    data = json.loads(re.search(r'<script type="application/json" class="fv-data">(.*?)</script>', page,
                                re.S).group(1))
    assert evil in [r[0] for rows in data["rows"].values() for r in rows]


def test_compact_reports_leave_the_viewer_out(full):
    secs = sections(full, compact=True)
    assert all(s.viewer is None for s in secs)
    page = render_page("t", secs)
    assert "<script" not in page and "script-src 'none'" in page
    assert 'class="banner"' in page  # the warning stays in assembled reports
    assert 'href="#frame-' not in page  # no viewer there for a frame link to select


def test_long_run_animation_is_linked_not_embedded(full, monkeypatch):
    _no_embedding(monkeypatch)
    monkeypatch.setattr(frame_viewer, "ANIMATION_BUDGET", (full / "saliency.gif").stat().st_size - 1)
    page = render_page("t", sections(full))
    assert "data:image/gif" not in page and 'href="saliency.gif"' in page
    monkeypatch.setattr(frame_viewer, "ANIMATION_BUDGET", (full / "saliency.gif").stat().st_size)
    assert "data:image/gif" in render_page("t", sections(full))


def test_long_per_frame_tables_stay_files_beside_the_report(monkeypatch):
    df = pd.DataFrame({"model": ["a<b>", "a<b>", "c"], "frame": [4, 5, 4], "completeness": [0.5, float("nan"), 2.0]})
    monkeypatch.setattr(frame_viewer, "PER_FRAME_ROWS", 3)
    shown = frame_viewer.per_frame_table(df, "completeness.csv").html
    assert shown.count('<a href="#frame-4">4</a>') == 2 and '<a href="#frame-5">5</a>' in shown
    assert "a&lt;b&gt;" in shown and "<b>" not in shown and "n/a" in shown and "0.5" in shown
    monkeypatch.setattr(frame_viewer, "PER_FRAME_ROWS", 2)
    linked = frame_viewer.per_frame_table(df, "completeness.csv").html
    assert '<a href="completeness.csv">' in linked and "3 rows" in linked and "#frame-" not in linked


def test_prediction_without_a_viewer_has_no_frame_links(tmp_path):
    """A consistency report shows the prediction but has no viewer: no #frame-N links."""
    import pandas as pd

    from avo_xai.report.frame_viewer import prediction_sections

    rows = [{"model": "m", "frame": t, "est_speed_m": 1.0, "gt_speed_m": 1.1, "speed_error_m": -0.1,
             "est_yaw_rate_deg": 0.1, "gt_yaw_rate_deg": 0.0, "yaw_error_deg": 0.1, "trans_error_m": 0.1,
             "rot_error_deg": 0.1} for t in range(1, 6)]
    pd.DataFrame(rows).to_csv(tmp_path / "prediction.csv", index=False)
    with_viewer = prediction_sections(tmp_path)
    without = prediction_sections(tmp_path, viewer=False)
    assert any("#frame-" in t.html for s in with_viewer for t in s.tables)
    assert not any("#frame-" in t.html for s in without for t in s.tables)
    assert len(without[0].tables) == 2  # the per-frame table is still there
