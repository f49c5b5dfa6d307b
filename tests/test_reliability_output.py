"""Output safety (issue 13): --out never destroys inputs or foreign folders, unwritable outputs
fail before any work with one line, damaged result folders give one line, and the temporary
folders of killed runs are cleaned up."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from avo_xai import _fs
from avo_xai._fs import atomic_dir, atomic_file, check_output_dir, check_output_file, remove_stale_partials
from avo_xai.cli.main import main
from avo_xai.errors import OutputError, ResultError
from avo_xai.results import build_manifest, write_manifest


def _cli(*args) -> int:
    return main([str(a) for a in args])


def _one_line_error(capsys) -> str:
    """The command's stderr: exactly one avo-xai error line, no traceback."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("avo-xai: no --kitti-root")]
    assert len(lines) == 1 and lines[0].startswith("avo-xai: error: "), err
    assert "Traceback" not in err
    return lines[0]


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` with its sha256: to show that nothing was touched."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _no_work(monkeypatch) -> None:
    """Make every computation fail loudly: the checks must refuse before any of it runs."""
    def boom(*a, **k):
        raise AssertionError("work started before --out was checked")

    import avo_xai.analyses.loss_trace as lt
    import avo_xai.analyses.saliency as sal
    import avo_xai.evaluation.evaluate as ev

    monkeypatch.setattr(lt, "run_loss_trace", boom)
    monkeypatch.setattr(sal, "run_saliency", boom)
    monkeypatch.setattr(ev, "evaluate_models", boom)


@pytest.fixture()
def kitti_copy(kitti_mini, tmp_path) -> Path:
    """A private copy of kitti_mini (destructive tests never point at the fixture itself)."""
    root = tmp_path / "data" / "kitti"
    shutil.copytree(kitti_mini, root)
    return root


@pytest.fixture()
def models(tiny_checkpoints) -> str:
    return f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"


def _loss_args(kitti_root, models, out, *extra):
    return ["loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_root, "--models", models,
            "--backend", "torch", *extra, "--out", out]


@pytest.fixture(scope="module")
def loss_result(tmp_path_factory, kitti_mini, tiny_checkpoints) -> Path:
    """A real loss result folder (module-wide; tests copy it before damaging it)."""
    out = tmp_path_factory.mktemp("loss") / "loss"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert _cli(*_loss_args(kitti_mini, models, out)) == 0
    return out


# -- rule 1: an existing folder is replaced only when it is an earlier avo-xai result ------------
def test_loss_out_a_foreign_folder_is_refused_and_untouched(kitti_mini, models, tmp_path, capsys, monkeypatch):
    out = tmp_path / "mine"
    (out / "sub").mkdir(parents=True)
    (out / "thesis.tex").write_text("years of work")
    (out / "sub" / "data.bin").write_bytes(b"\x00\x01")
    before = _snapshot(out)
    _no_work(monkeypatch)
    assert _cli(*_loss_args(kitti_mini, models, out)) == 1
    line = _one_line_error(capsys)
    assert str(out) in line and "not an avo-xai result" in line
    assert _snapshot(out) == before


def test_loss_replaces_its_own_earlier_result_and_an_empty_folder(kitti_mini, models, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()  # an empty existing folder is fine
    assert _cli(*_loss_args(kitti_mini, models, out)) == 0
    first = json.loads((out / "manifest.json").read_text())["created"]
    (out / "stale.txt").write_text("from the first run")
    assert _cli(*_loss_args(kitti_mini, models, out)) == 0  # an earlier loss result: replaced
    assert (out / "loss.csv").is_file() and not (out / "stale.txt").exists()
    assert json.loads((out / "manifest.json").read_text())["kind"] == "loss" and first
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp folders left


def test_a_result_of_another_kind_is_not_replaced(kitti_mini, models, tmp_path, capsys, monkeypatch):
    out = tmp_path / "sal"
    out.mkdir()
    write_manifest(out, build_manifest("saliency", {}))
    (out / "completeness.csv").write_text("model,completeness\n")
    before = _snapshot(out)
    _no_work(monkeypatch)
    assert _cli(*_loss_args(kitti_mini, models, out)) == 1
    assert "holds a saliency result" in _one_line_error(capsys)
    assert _snapshot(out) == before


@pytest.mark.parametrize("manifest", ['["kind", "loss"]', '{"kind": "photos"}', "not json"])
def test_a_folder_with_a_foreign_manifest_is_not_replaced(tmp_path, manifest):
    out = tmp_path / "x"
    out.mkdir()
    (out / "manifest.json").write_text(manifest)
    with pytest.raises(OutputError, match="not an avo-xai manifest"):
        check_output_dir(out, kind="loss")
    with pytest.raises(OutputError, match="not an avo-xai manifest"), atomic_dir(out) as tmp:
        write_manifest(tmp, build_manifest("loss", {}))
    assert (out / "manifest.json").read_text() == manifest


def test_atomic_dir_never_deletes_a_foreign_folder_that_appears_meanwhile(tmp_path):
    """The library API is safe too: the replace rule is checked again at the rename."""
    out = tmp_path / "r"
    with pytest.raises(OutputError, match="not an avo-xai result"):
        with atomic_dir(out) as tmp:
            write_manifest(tmp, build_manifest("loss", {}))
            out.mkdir()
            (out / "precious.txt").write_text("keep")  # someone else's folder, created while we wrote
    assert (out / "precious.txt").read_text() == "keep"
    assert [p.name for p in tmp_path.iterdir()] == ["r"]  # our temporary folder is gone


def test_atomic_dir_replaces_an_earlier_result(tmp_path):
    out = tmp_path / "r"
    for k in range(2):
        with atomic_dir(out) as tmp:
            write_manifest(tmp, build_manifest("evaluate", {"k": k}))
    assert json.loads((out / "manifest.json").read_text())["parameters"] == {"k": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["r"]


def test_out_equal_to_kitti_root_keeps_every_input_byte(kitti_copy, models, capsys, monkeypatch):
    before = _snapshot(kitti_copy)
    assert len(before) > 10
    _no_work(monkeypatch)
    assert _cli(*_loss_args(kitti_copy, models, kitti_copy)) == 1
    line = _one_line_error(capsys)
    assert f"--out {kitti_copy} is {kitti_copy}, an input of this run" in line
    assert _snapshot(kitti_copy) == before


@pytest.mark.parametrize("where", ["sequence", "parent", "inside"])
def test_out_inside_or_containing_the_kitti_root_is_refused(kitti_copy, models, capsys, monkeypatch, where):
    out = {"sequence": kitti_copy / "sequences" / "06", "parent": kitti_copy.parent,
           "inside": kitti_copy / "runs" / "loss"}[where]
    before = _snapshot(kitti_copy)
    _no_work(monkeypatch)
    assert _cli(*_loss_args(kitti_copy, models, out)) == 1
    line = _one_line_error(capsys)
    assert {"sequence": "lies inside", "parent": "contains", "inside": "lies inside"}[where] in line
    assert _snapshot(kitti_copy) == before and not (kitti_copy / "runs").exists()


def test_out_containing_a_checkpoint_is_refused(kitti_mini, tiny_checkpoints, tmp_path, capsys, monkeypatch):
    folder = tmp_path / "ckpts"
    folder.mkdir()
    ckpt = folder / "avo.pt"
    shutil.copy(tiny_checkpoints["avo"], ckpt)
    before = _snapshot(folder)
    _no_work(monkeypatch)
    assert _cli(*_loss_args(kitti_mini, str(ckpt), folder)) == 1
    assert f"contains {ckpt}" in _one_line_error(capsys)
    assert _snapshot(folder) == before


@pytest.mark.parametrize("exists", [True, False])
def test_out_inside_the_data_cache_is_refused(kitti_mini, models, tmp_path, capsys, monkeypatch, exists):
    from avo_xai.data.builtin import CACHE_ENV, cache_dir

    if not exists:  # a cache not made yet is still avo-xai's: a result there would sit among its data
        monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    _no_work(monkeypatch)
    out = cache_dir() / "builtin" / "mine"
    assert _cli(*_loss_args(kitti_mini, models, out)) == 1
    assert f"lies inside {cache_dir()}, an input of this run" in _one_line_error(capsys)
    assert not out.exists()


def _masks(folder: Path) -> Path:
    folder.mkdir(parents=True)
    for f in range(8):
        m = np.full((370, 1226), 11, np.uint8)
        m[220:] = 7
        cv2.imwrite(str(folder / f"{f:06d}.png"), m)
    return folder


@pytest.mark.parametrize("command", ["consistency", "loss"])
def test_out_equal_to_the_masks_folder_is_refused(kitti_mini, models, tmp_path, capsys, monkeypatch, command):
    masks = _masks(tmp_path / "masks")
    before = _snapshot(masks)
    _no_work(monkeypatch)
    args = [command, "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models", models,
            "--seg-masks", masks, "--out", masks]
    if command == "consistency":
        args[-2:-2] = ["--steps", "4", "--no-cache"]
    assert _cli(*args) == 1
    assert f"is {masks}, an input of this run" in _one_line_error(capsys)
    assert _snapshot(masks) == before


def test_saliency_out_dot_is_refused(kitti_mini, models, tmp_path, capsys, monkeypatch):
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    _no_work(monkeypatch)
    assert _cli("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models", models,
                "--steps", "4", "--no-cache", "--out", ".") == 1
    assert "is the current folder" in _one_line_error(capsys)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_evaluate_out_a_foreign_folder_is_refused(kitti_mini, models, tmp_path, capsys, monkeypatch):
    out = tmp_path / "photos"
    out.mkdir()
    (out / "a.jpg").write_bytes(b"jpeg")
    _no_work(monkeypatch)
    assert _cli("evaluate", "--seq", "06", "--kitti-root", kitti_mini, "--models", models, "--backend", "torch",
                "--out", out) == 1
    assert "not an avo-xai result" in _one_line_error(capsys)
    assert (out / "a.jpg").read_bytes() == b"jpeg"


def test_report_png_refuses_a_foreign_folder_and_replaces_its_own(loss_result, tmp_path, capsys):
    out = tmp_path / "sheets"
    out.mkdir()
    (out / "keep.txt").write_text("keep")
    assert _cli("report", "--from", loss_result, "--out", out, "--format", "png") == 1
    assert "not an avo-xai result" in _one_line_error(capsys)
    assert (out / "keep.txt").read_text() == "keep"
    fresh = tmp_path / "fresh"
    for _ in range(2):  # the second run replaces the first: a PNG folder is an avo-xai result
        assert _cli("report", "--from", loss_result, "--out", fresh, "--format", "png") == 0
    assert json.loads((fresh / "manifest.json").read_text())["kind"] == "report"
    assert sorted(p.name for p in fresh.glob("*.png")) == ["01_loss_loss_trace.png"]


def test_report_never_writes_into_or_over_a_folder_it_reads(loss_result, tmp_path, capsys):
    res = tmp_path / "loss"
    shutil.copytree(loss_result, res)
    before = _snapshot(res)
    assert _cli("report", "--from", res, "--out", res, "--format", "png") == 1
    assert f"is {res}, an input of this run" in _one_line_error(capsys)
    assert _cli("report", "--from", res, "--out", res / "report.html") == 1
    assert "lies inside" in _one_line_error(capsys)
    assert _cli("report", "--from", res, "--out", res) == 1  # html into the folder: its report.html
    assert "lies inside" in _one_line_error(capsys)
    assert _snapshot(res) == before


# -- single files never overwrite an input ---------------------------------------------------------
def test_export_out_equal_to_the_checkpoint_is_refused(tiny_checkpoints, tmp_path, capsys):
    ckpt = tmp_path / "avo.pt"
    shutil.copy(tiny_checkpoints["avo"], ckpt)
    before = ckpt.read_bytes()
    assert _cli("export", "--model", ckpt, "--out", ckpt) == 1
    assert f"is the input file {ckpt}" in _one_line_error(capsys)
    assert ckpt.read_bytes() == before


def test_train_out_equal_to_init_is_refused(tiny_checkpoints, kitti_mini, tmp_path, capsys):
    ckpt = tmp_path / "avo.pt"
    shutil.copy(tiny_checkpoints["avo"], ckpt)
    before = ckpt.read_bytes()
    assert _cli("train", "--model", "avo", "--config", "tiny", "--kitti-root", kitti_mini, "--train-seqs", "06",
                "--epochs", "1", "--init", ckpt, "--out", ckpt) == 1
    assert f"is the input file {ckpt}" in _one_line_error(capsys)
    assert ckpt.read_bytes() == before


def _pose_files(tmp_path: Path, kitti_mini: Path) -> tuple[Path, Path]:
    gt = tmp_path / "gt.txt"
    shutil.copy(kitti_mini / "poses" / "06.txt", gt)
    est = tmp_path / "est.txt"
    shutil.copy(gt, est)
    return gt, est


@pytest.mark.parametrize("which", ["gt", "est"])
def test_metrics_json_equal_to_a_pose_file_is_refused(kitti_mini, tmp_path, capsys, which):
    gt, est = _pose_files(tmp_path, kitti_mini)
    target = {"gt": gt, "est": est}[which]
    before = target.read_bytes()
    assert _cli("metrics", "--gt", gt, "--est", est, "--json", target) == 1
    assert f"--json {target} is the input file" in _one_line_error(capsys)
    assert target.read_bytes() == before


def test_metrics_json_through_a_link_to_a_pose_file_is_refused(kitti_mini, tmp_path, capsys):
    gt, est = _pose_files(tmp_path, kitti_mini)
    link = tmp_path / "link.json"
    os.link(est, link)  # a hard link: another name of the same file
    assert _cli("metrics", "--gt", gt, "--est", est, "--json", link) == 1
    assert "is the input file" in _one_line_error(capsys)


# -- rule 2: unwritable outputs fail before any work, in one line ---------------------------------
def test_loss_out_under_a_regular_file_fails_before_work(kitti_mini, models, tmp_path, capsys, monkeypatch):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    _no_work(monkeypatch)
    assert _cli(*_loss_args(kitti_mini, models, blocker / "sub")) == 1
    line = _one_line_error(capsys)
    assert line == (f"avo-xai: error: --out {blocker / 'sub'} cannot be created: {blocker} is a file, not a "
                    "folder; give a writable location")


def test_report_png_out_a_file_is_refused(loss_result, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert _cli("report", "--from", loss_result, "--out", f, "--format", "png") == 1
    assert _one_line_error(capsys) == (f"avo-xai: error: --out {f} is a file, not a folder; give a new folder for "
                                       "the results")
    assert f.read_text() == "x"


@contextlib.contextmanager
def _immutable(folder: Path):
    """``chattr +i``: unwritable even for root (the tests run as root, where modes do not stop
    writes). Skips where the file system has no such attribute."""
    folder.mkdir(parents=True, exist_ok=True)
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(folder)],
                                                        capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available here")
    try:
        yield folder
    finally:
        subprocess.run(["chattr", "-i", str(folder)], check=True)


def test_out_in_an_immutable_folder_fails_before_work(kitti_mini, models, tmp_path, capsys, monkeypatch):
    _no_work(monkeypatch)
    with _immutable(tmp_path / "ro") as ro:
        assert _cli(*_loss_args(kitti_mini, models, ro / "loss")) == 1
        line = _one_line_error(capsys)
        assert line == (f"avo-xai: error: --out {ro / 'loss'} cannot be written (Operation not permitted); give a "
                        "writable location")


def test_out_an_immutable_result_folder_fails_before_work(loss_result, kitti_mini, models, tmp_path, capsys,
                                                          monkeypatch):
    res = tmp_path / "loss"
    shutil.copytree(loss_result, res)
    _no_work(monkeypatch)
    with _immutable(res):
        assert _cli(*_loss_args(kitti_mini, models, res)) == 1
        assert f"--out {res} cannot be written" in _one_line_error(capsys)


def test_export_and_metrics_on_unwritable_locations_are_one_line(tiny_checkpoints, kitti_mini, tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    assert _cli("export", "--model", tiny_checkpoints["avo"], "--out", blocker / "m.onnx") == 1
    assert f"--out {blocker / 'm.onnx'} cannot be created" in _one_line_error(capsys)
    gt, est = _pose_files(tmp_path, kitti_mini)
    assert _cli("metrics", "--gt", gt, "--est", est, "--json", blocker / "m.json") == 1
    assert f"--json {blocker / 'm.json'} cannot be created" in _one_line_error(capsys)
    with _immutable(tmp_path / "ro") as ro:
        assert _cli("metrics", "--gt", gt, "--est", est, "--json", ro / "m.json") == 1
        assert "cannot be written" in _one_line_error(capsys)


def test_atomic_file_turns_storage_errors_into_one_line(tmp_path, monkeypatch):
    """Past the early checks (the disk fills, the mount turns read-only): OutputError, not OSError."""
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="cannot write"), atomic_file(blocker / "x.json") as fh:
        fh.write("{}")

    def read_only(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(_fs.os, "replace", read_only)
    with pytest.raises(OutputError, match="Read-only file system"), atomic_file(tmp_path / "y.json") as fh:
        fh.write("{}")
    assert list(tmp_path.iterdir()) == [blocker]  # the temporary file is removed


def test_atomic_file_passes_the_writers_own_errors_through(tmp_path):
    with pytest.raises(KeyError), atomic_file(tmp_path / "y.json") as fh:
        fh.write("{}")
        raise KeyError("the writer's bug")
    assert list(tmp_path.iterdir()) == []


# -- rule 3: damaged result folders give one line naming the file ---------------------------------
def _damaged(loss_result: Path, tmp_path: Path, damage) -> Path:
    res = tmp_path / "loss"
    shutil.copytree(loss_result, res)
    damage(res)
    return res


_DAMAGES = [
    ("manifest_list", "manifest.json holds a JSON list"),
    ("manifest_number", "manifest.json holds a JSON int"),
    ("csv_missing", "loss.csv is missing"),
    ("csv_garbage", "loss.csv is not a readable CSV table"),
    ("csv_empty", "loss.csv is not a readable CSV table"),
    ("csv_columns", "loss.csv lacks the columns frame, loss"),
    ("csv_text", "loss.csv has non-numbers in column loss"),
    ("parameters_missing", "manifest.json lacks the parameter"),
]


@pytest.mark.parametrize("fmt, case, expect", [("html", *d) for d in _DAMAGES]
                         + [("html", "fluctuation_missing", "fluctuation.csv is missing")]  # the PNGs do not read it
                         + [("png", *d) for d in _DAMAGES])
def test_report_from_a_damaged_folder_is_one_line(loss_result, tmp_path, capsys, case, expect, fmt):
    def damage(res: Path) -> None:
        m = json.loads((res / "manifest.json").read_text())
        if case == "manifest_list":
            (res / "manifest.json").write_text(json.dumps([m]))
        elif case == "manifest_number":
            (res / "manifest.json").write_text("3")
        elif case == "csv_missing":
            (res / "loss.csv").unlink()
        elif case == "csv_garbage":
            (res / "loss.csv").write_bytes(b'model,frame,loss\n"unterminated,1,2\n\x00\xff\xfe,3\n')
        elif case == "csv_empty":
            (res / "loss.csv").write_text("")
        elif case == "csv_columns":
            (res / "loss.csv").write_text("model,when,value\na,1,2\n")
        elif case == "csv_text":
            (res / "loss.csv").write_text("model,frame,loss\na,1,high\n")
        elif case == "fluctuation_missing":
            (res / "fluctuation.csv").unlink()
        elif case == "parameters_missing":
            m["parameters"] = {}
            (res / "manifest.json").write_text(json.dumps(m))

    res = _damaged(loss_result, tmp_path, damage)
    out = tmp_path / ("r.html" if fmt == "html" else "png")
    assert _cli("report", "--from", res, "--out", out, "--format", fmt) == 1
    line = _one_line_error(capsys)
    assert expect in line and str(res) in line
    assert not out.exists()


def test_damaged_consistency_and_evaluate_folders_are_one_line(tmp_path):
    from avo_xai.report.sections import figures, sections

    cons = tmp_path / "cons"
    cons.mkdir()
    write_manifest(cons, build_manifest("consistency", {"seq": "06", "frames": "3:5"}))
    (cons / "top.csv").write_text("model,frame,category\nm,3,road\n")
    (cons / "categories.json").write_text('["road"]')
    with pytest.raises(ResultError, match="categories.json holds a JSON list"):
        figures(cons)
    (cons / "categories.json").write_text('{"sky": [0, 0, 255]}')
    with pytest.raises(ResultError, match="no colour for"):
        figures(cons)
    ev = tmp_path / "ev"
    ev.mkdir()
    write_manifest(ev, build_manifest("evaluate", {}))
    (ev / "table1.csv").write_text("seq,a\n06,1\n")
    (ev / "metrics.json").write_text('{"model": "a"}')
    with pytest.raises(ResultError, match="metrics.json holds a JSON dict, not a list"):
        sections(ev)


# -- rule 4: temporary folders of killed runs are removed -----------------------------------------
def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_partials_of_dead_processes_are_removed_and_live_ones_stay(tmp_path):
    out = tmp_path / "res"
    host, dead = _fs._host(), _dead_pid()
    stale = tmp_path / f".res.{dead}@{host}.abc123.partial"
    stale_old = tmp_path / f".res.old-{dead}@{host}.0a1b2c3d"
    live = tmp_path / f".res.{os.getpid()}@{host}.def456.partial"
    elsewhere = tmp_path / f".res.{dead}@another-host.ghi789.partial"  # a shared disk: not ours to judge
    unknown = tmp_path / ".res.legacy12.partial"  # written before owners were recorded
    other_name = tmp_path / f".res2.{dead}@{host}.jkl012.partial"  # another output's
    for d in (stale, stale_old, live, elsewhere, unknown, other_name):
        (d / "panels").mkdir(parents=True)
        (d / "panels" / "big.npz").write_bytes(b"0" * 1000)
    out.mkdir()  # the result the killed run had replaced: its moved-aside copy is garbage
    write_manifest(out, build_manifest("loss", {}))
    with atomic_dir(out) as tmp:
        assert tmp.name.startswith(f".res.{os.getpid()}@{host}.") and tmp.name.endswith(".partial")
        write_manifest(tmp, build_manifest("loss", {}))
    assert not stale.exists() and not stale_old.exists()
    assert live.is_dir() and elsewhere.is_dir() and unknown.is_dir() and other_name.is_dir()
    assert remove_stale_partials(out) == []  # nothing more to do


def test_a_previous_result_left_aside_by_a_killed_run_is_restored_not_removed(tmp_path):
    """Killed between moving the previous result aside and renaming the new one in: the moved
    folder is the only copy, so it goes back to its place; a legacy-named one beside an existing
    result is removed."""
    out = tmp_path / "res"
    dead = _dead_pid()
    aside = tmp_path / f".res.old-{dead}@{_fs._host()}.0a1b2c3d"
    aside.mkdir()
    write_manifest(aside, build_manifest("loss", {"run": "previous"}))
    assert remove_stale_partials(out) == []
    assert json.loads((out / "manifest.json").read_text())["parameters"] == {"run": "previous"}
    legacy = tmp_path / f".res.old-{dead}"
    legacy.mkdir()
    assert remove_stale_partials(out) == [legacy] and out.is_dir()


def test_check_output_dir_also_cleans_up(tmp_path):
    stale = tmp_path / f".res.{_dead_pid()}@{_fs._host()}.abc123.partial"
    stale.mkdir()
    check_output_dir(tmp_path / "res")
    assert not stale.exists()


def test_the_partial_of_a_sigkilled_writer_is_removed_by_the_next_write(tmp_path):
    out = tmp_path / "res"
    code = ("import sys, time\nfrom pathlib import Path\nfrom avo_xai._fs import atomic_dir\n"
            "with atomic_dir(sys.argv[1]) as tmp:\n"
            "    (tmp / 'half.bin').write_bytes(b'0' * 100000)\n"
            "    print(tmp, flush=True)\n"
            "    time.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        partial = Path(proc.stdout.readline().strip())
        assert partial.is_dir() and partial.parent == tmp_path
        # while the writer lives, another write of the same output leaves its folder alone
        with atomic_dir(out) as tmp:
            write_manifest(tmp, build_manifest("loss", {}))
        assert partial.is_dir()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    assert partial.is_dir()  # SIGKILL runs no cleanup
    with atomic_dir(out) as tmp:
        write_manifest(tmp, build_manifest("loss", {}))
    assert not partial.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res"]


# -- the check itself -------------------------------------------------------------------------------
def test_check_output_file_allows_new_files_beside_inputs(tmp_path):
    gt = tmp_path / "gt.txt"
    gt.write_text("1")
    assert check_output_file(tmp_path / "m.json", [gt]) == (tmp_path / "m.json").resolve()
    with pytest.raises(OutputError, match="is a folder"):
        check_output_file(tmp_path, [gt])
