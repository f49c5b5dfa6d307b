"""The saliency report in a real headless browser (Debian's Chromium through playwright; no
browser is ever downloaded): the page loads without console errors, the slider, the buttons,
the arrow keys, the map toggle and the frame links select what they should, and a report that
references its panels loads them from the files beside it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from avo_xai.report import frame_viewer
from avo_xai.report.html import render_report
from avo_xai.report.sections import sections

from test_frame_viewer import FRAMES, add_viewer_files, copy_result, saliency_run

pytestmark = [pytest.mark.xdist_group("browser"), pytest.mark.slow]

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic"]


def _unavailable(reason: str):
    """Skip without a browser, except where CI demands the browser test (AVO_XAI_REQUIRE_BROWSER=1)."""
    if os.environ.get("AVO_XAI_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{reason}, and AVO_XAI_REQUIRE_BROWSER=1 requires the browser test (apt-get install chromium)")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser():
    if not CHROMIUM.is_file():
        _unavailable(f"{CHROMIUM} is missing")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture(scope="module")
def reports(tiny_checkpoints, kitti_mini, tmp_path_factory) -> dict[str, Path]:
    """One result folder with two reports: panels embedded, and panels referenced as files."""
    root = tmp_path_factory.mktemp("browser")
    run = saliency_run(tiny_checkpoints, kitti_mini, root / "run")
    folder = add_viewer_files(copy_result(run, root / "sal"))
    (folder / "report.html").unlink()
    embedded = render_report(folder / "report.html", "embedded", sections(folder))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(frame_viewer, "EMBED_BUDGET", 0)
        files = render_report(folder / "report-files.html", "files", sections(folder))
    return {"embedded": embedded, "files": files}


def _open(browser, path: Path, hash_: str = ""):
    page = browser.new_page()
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.goto(path.as_uri() + hash_)
    page.wait_for_selector(".fv-label")
    return page, problems


def _loaded(page) -> None:
    """Wait until the viewer's image has decoded (naturalWidth > 0)."""
    page.wait_for_function("() => { const i = document.querySelector('.fv-image');"
                           " return i.complete && i.naturalWidth > 0; }", timeout=10_000)


def test_embedded_report_browses_every_frame(browser, reports):
    page, problems = _open(browser, reports["embedded"])
    label, img = page.locator(".fv-label"), page.locator(".fv-image")
    try:
        assert label.text_content() == f"frame {FRAMES[0]} (1 of {len(FRAMES)})"
        _loaded(page)
        first = img.get_attribute("src")
        assert first.startswith("data:image/jpeg;base64,")
        # the slider (all frames, by index)
        slider = page.locator(".fv-slider")
        assert slider.get_attribute("max") == str(len(FRAMES) - 1)
        slider.fill("2")
        assert label.text_content().startswith(f"frame {FRAMES[2]} ")
        third = img.get_attribute("src")
        assert third != first and page.url.endswith(f"#frame-{FRAMES[2]}")
        # the arrow keys with the focus on the page, and the buttons
        page.locator("h1").click()
        page.keyboard.press("ArrowRight")
        assert label.text_content().startswith(f"frame {FRAMES[3]} ")
        assert img.get_attribute("src") not in (first, third)
        page.keyboard.press("ArrowLeft")
        page.keyboard.press("ArrowLeft")
        assert label.text_content().startswith(f"frame {FRAMES[1]} ")
        page.locator(".fv-next").click()
        assert label.text_content().startswith(f"frame {FRAMES[2]} ") and img.get_attribute("src") == third
        # the map toggle: the same frame, the signed panel
        page.check("input.fv-map[value=signed]")
        assert label.text_content().startswith(f"frame {FRAMES[2]} ")
        signed = img.get_attribute("src")
        assert signed.startswith("data:image/jpeg") and signed != third
        _loaded(page)
        page.check("input.fv-map[value=combined]")
        assert img.get_attribute("src") == third
        # this frame's rows under the panel: one per model
        assert page.locator(".fv-table tbody tr").count() == 2
        # a frame link of a per-frame table (far below, folded until its line is clicked) selects its
        # frame and brings the viewer into view
        for summary in page.locator("details.folded-table > summary").all():
            summary.click()
        for _ in range(2):
            page.locator(f'a[href="#frame-{FRAMES[4]}"]').last.click()
            assert label.text_content().startswith(f"frame {FRAMES[4]} ")
            assert abs(page.evaluate("document.querySelector('.frame-viewer').getBoundingClientRect().top")) < 50
            page.locator(".fv-prev").click()
            assert label.text_content().startswith(f"frame {FRAMES[3]} ")
        # the banner is shown at the top
        assert page.locator(".banner").first.is_visible()
        assert problems == []
    finally:
        page.close()


def test_referencing_report_loads_panels_from_files_beside_it(browser, reports):
    page, problems = _open(browser, reports["files"], f"#frame-{FRAMES[3]}")  # a link into the report
    img = page.locator(".fv-image")
    try:
        assert page.locator(".fv-label").text_content().startswith(f"frame {FRAMES[3]} ")
        assert img.get_attribute("src") == f"panels/{FRAMES[3]:06d}.png"
        _loaded(page)
        width = page.evaluate("document.querySelector('.fv-image').naturalWidth")
        import cv2

        assert width == cv2.imread(str(reports["files"].parent / "panels" / f"{FRAMES[3]:06d}.png")).shape[1]
        page.locator(".fv-slider").fill("0")
        assert img.get_attribute("src") == f"panels/{FRAMES[0]:06d}.png"
        _loaded(page)
        page.check("input.fv-map[value=signed]")
        assert img.get_attribute("src") == f"panels-signed/{FRAMES[0]:06d}.png"
        _loaded(page)
        assert page.locator(".fv-status").text_content() == ""
        assert problems == []
    finally:
        page.close()


@pytest.fixture(scope="module")
def loss_run(tiny_checkpoints, kitti_mini, tmp_path_factory) -> Path:
    """A loss result of the saliency run's frames (the other part of an assembled report)."""
    from avo_xai.cli.main import main

    loss = tmp_path_factory.mktemp("browser-loss") / "loss"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert main(["loss", "--seq", "06", "--frames", "3:8", "--kitti-root", str(kitti_mini), "--models", models,
                 "--out", str(loss)]) == 0
    return loss


def test_an_assembled_report_keeps_the_viewer_of_its_saliency_part(browser, reports, loss_run, tmp_path):
    """``report --from`` (as ``make demo`` assembles the demo) browses the saliency part's frames
    like its own report does, with panels embedded or, past the budget, referenced from the
    report's own folder."""
    from avo_xai.cli.main import main

    sal, loss = reports["embedded"].parent, loss_run
    out = tmp_path / "elsewhere" / "demo.html"
    assert main(["report", "--from", str(sal), str(loss), "--out", str(out)]) == 0
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(frame_viewer, "EMBED_BUDGET", 0)
        linked = tmp_path / "elsewhere" / "linked.html"
        assert main(["report", "--from", str(sal), str(loss), "--out", str(linked)]) == 0
    beside = Path(os.path.relpath(sal / "panels", linked.parent)).as_posix()
    for path, src in ((out, "data:image/jpeg;base64,"), (linked, beside)):
        page, problems = _open(browser, path)
        try:
            label, img = page.locator(".fv-label"), page.locator(".fv-image")
            assert label.text_content() == f"frame {FRAMES[0]} (1 of {len(FRAMES)})"
            _loaded(page)
            assert img.get_attribute("src").startswith(src)
            page.locator(".fv-next").click()
            assert label.text_content().startswith(f"frame {FRAMES[1]} ")
            _loaded(page)
            assert page.get_by_text("Loss trace", exact=False).count() > 0
            assert problems == []
        finally:
            page.close()


def test_per_frame_tables_fold_under_their_plot_and_no_table_overflows_the_page(browser, reports, loss_run,
                                                                                tmp_path):
    """Issue 34: in the assembled report the per-frame tables (prediction, completeness, loss)
    followed the viewer as long walls of numbers, and a per-model table ran past the right edge
    at 1400 px. Each per-frame table is folded under a small plot of its columns and opens on a
    click (its frame links then select frames); every table stays inside the page, a wide one
    scrolling sideways in its own box."""
    from avo_xai.cli.main import main

    out = tmp_path / "demo.html"
    assert main(["report", "--from", str(reports["embedded"].parent), str(loss_run), "--out", str(out)]) == 0
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    problems: list[str] = []
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    try:
        page.goto(out.as_uri())
        page.wait_for_selector(".fv-label")
        folded = page.locator("details.folded-table")
        names = [folded.nth(k).locator("summary").text_content() for k in range(folded.count())]
        assert [n.split(" rows of ")[1].split(" ")[0] for n in names] == ["prediction.csv", "completeness.csv",
                                                                            "loss.csv"], names
        for k in range(folded.count()):
            box = folded.nth(k)
            assert box.get_attribute("open") is None and not box.locator("table").is_visible()
            # the plot above it, decoded
            assert box.evaluate("d => { const f = d.previousElementSibling; const i = f && f.querySelector('img');"
                                " return f.matches('figure.table-plot') && i.complete && i.naturalWidth > 0; }")
        first = folded.first
        first.locator("summary").click()
        assert first.get_attribute("open") is not None and first.locator("table").is_visible()
        assert not folded.nth(1).locator("table").is_visible()  # the others stay folded
        first.locator(f'a[href="#frame-{FRAMES[2]}"]').first.click()  # a frame link of the opened table
        assert page.locator(".fv-label").first.text_content().startswith(f"frame {FRAMES[2]} ")
        first.locator("summary").click()
        assert first.get_attribute("open") is None
        for k in range(folded.count()):  # every table shown, for the width check
            folded.nth(k).locator("summary").click()
        width = page.evaluate("document.documentElement.clientWidth")
        assert page.evaluate("document.documentElement.scrollWidth") <= width
        boxes = page.evaluate("""() => Array.from(document.querySelectorAll('table')).map(t => {
            const box = t.closest('.table-scroll');
            return box ? [box.getBoundingClientRect().right, box.scrollWidth, box.clientWidth,
                          getComputedStyle(box).overflowX] : [t.getBoundingClientRect().right, 0, 0, 'none']; })""")
        assert all(right <= width for right, *_ in boxes), boxes
        wide = [b for b in boxes if b[1] > b[2]]
        assert wide and all(b[3] == "auto" for b in wide)  # the per-model tables: wider than the page, scrolled
        assert problems == []
    finally:
        page.close()
