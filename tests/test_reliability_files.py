"""File outputs never destroy a foreign file (issue 34, item 1): every command that writes a single
file (train's checkpoint and its .state and .history.json, export's ONNX, report's HTML, metrics'
--json) refuses an existing file avo-xai did not write, in one line and before any work, replaces an
earlier avo-xai output of the same kind (recognised by the metadata avo-xai writes into it, not by
its name) and refuses an avo-xai output of another kind."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch

from avo_xai import _fs
from avo_xai._fs import atomic_file, check_replaceable_file, file_kind
from avo_xai.cli.main import main
from avo_xai.errors import OutputError
from helpers import one_error_line


def _cli(*args) -> int:
    return main([str(a) for a in args])


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _refused(capsys, argv: list, foreign: Path, expect: str) -> str:
    """Run ``argv``: exit code not 0, one error line naming ``foreign`` and ``expect``, and
    ``foreign`` byte-identical afterwards."""
    before = _digest(foreign)
    assert _cli(*argv) != 0
    line = one_error_line(capsys.readouterr().err)
    assert str(foreign) in line and expect in line, line
    assert line.endswith("give a new file name, or remove that file yourself"), line
    assert _digest(foreign) == before
    return line


def _no_work(monkeypatch) -> None:
    """Make loading data or models fail loudly: the checks must refuse before any of it."""
    def boom(*a, **k):
        raise AssertionError("work started before the output file was checked")

    import avo_xai.cli.metrics_cmd as metrics_cmd
    import avo_xai.models.registry as registry
    import avo_xai.training.trainer as trainer

    monkeypatch.setattr(trainer, "load_sequence_data", boom)
    monkeypatch.setattr(registry, "load_model", boom)
    monkeypatch.setattr(metrics_cmd, "evaluate_pose_files", boom)


def _deepvo_pytorch_checkpoint(path: Path) -> Path:
    """A DeepVO-pytorch checkpoint as that project saves it: a bare state_dict."""
    from avo_xai.models.deepvo_pytorch import DeepVOPytorchNet

    torch.manual_seed(0)
    net = DeepVOPytorchNet((64, 192), hidden=16, widths=(8, 8, 16, 16, 16, 16, 32, 32, 32))
    torch.save(net.state_dict(), path)
    return path


def _foreign_onnx(path: Path) -> Path:
    """Someone else's ONNX model (an Identity graph)."""
    import onnx
    from onnx import TensorProto, helper

    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "theirs",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    onnx.save(helper.make_model(graph, producer_name="their-tool"), path)
    return path


def _train_args(root, out, *extra) -> list:
    return ["train", "--model", "avo", "--config", "tiny", "--kitti-root", root, "--train-seqs", "00",
            "--epochs", "1", "--batch-size", "4", "--min-len", "1", "--max-len", "2", "--threads", "1",
            *extra, "--out", out]


@pytest.fixture(scope="module")
def train_root(tmp_path_factory) -> Path:
    """A small KITTI-layout root to train on (one synthetic sequence 00)."""
    from avo_xai.data.synthetic import SequenceSpec, write_sequence

    root = tmp_path_factory.mktemp("train-data")
    write_sequence(SequenceSpec(seq="00", n_frames=40, height=64, width=208, seed=3), root, workers=1,
                   progress=False)
    return root


@pytest.fixture(scope="module")
def onnx_export(tmp_path_factory, tiny_checkpoints) -> Path:
    """An ONNX export of the tiny AVO written by `avo-xai export` (module-wide; tests copy it)."""
    out = tmp_path_factory.mktemp("onnx") / "avo.onnx"
    assert _cli("export", "--model", tiny_checkpoints["avo"], "--out", out) == 0
    return out


@pytest.fixture(scope="module")
def loss_result(tmp_path_factory, kitti_mini, tiny_checkpoints) -> Path:
    """A real loss result folder to build reports from."""
    out = tmp_path_factory.mktemp("loss") / "loss"
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    assert _cli("loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models", models,
                "--backend", "torch", "--out", out) == 0
    return out


def _pose_files(tmp_path: Path, kitti_mini: Path) -> tuple[Path, Path]:
    gt = tmp_path / "gt.txt"
    shutil.copy(kitti_mini / "poses" / "06.txt", gt)
    est = tmp_path / "est.txt"
    shutil.copy(gt, est)
    return gt, est


# -- train: the checkpoint and its side files -----------------------------------------------------
def test_train_out_a_users_text_file_is_refused_and_nothing_is_written_beside_it(train_root, tmp_path, capsys,
                                                                                  monkeypatch):
    precious = tmp_path / "tw" / "precious.txt"
    precious.parent.mkdir()
    precious.write_text("years of notes\n")
    _no_work(monkeypatch)
    line = _refused(capsys, _train_args(train_root, precious), precious, "is not an avo-xai checkpoint")
    assert line == (f"avo-xai: error: --out {precious} exists and is not an avo-xai checkpoint (avo-xai did not "
                    "write it), so it is not replaced; give a new file name, or remove that file yourself")
    assert sorted(p.name for p in precious.parent.iterdir()) == ["precious.txt"]  # no .state, no history


def test_train_out_a_deepvo_pytorch_checkpoint_is_refused(train_root, tmp_path, capsys, monkeypatch):
    theirs = _deepvo_pytorch_checkpoint(tmp_path / "users_own_weights.pt")
    _no_work(monkeypatch)
    _refused(capsys, _train_args(train_root, theirs), theirs, "is not an avo-xai checkpoint")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["users_own_weights.pt"]


def test_train_out_a_foreign_torch_file_is_refused_by_the_library_too(tmp_path):
    from avo_xai.training.trainer import TrainSettings, train
    from avo_xai.models import CONFIGS

    theirs = tmp_path / "model.pt"
    torch.save({"format": "their-checkpoint", "weights": torch.zeros(3)}, theirs)
    before = _digest(theirs)
    settings = TrainSettings(arch="avo", config=CONFIGS["tiny"], train_seqs=("06",), data_root="/nonexistent",
                             data_label="none")
    with pytest.raises(OutputError, match="is not an avo-xai checkpoint"):
        train(settings, theirs, progress=False)
    assert _digest(theirs) == before


@pytest.mark.parametrize("side", [".state", ".history.json"])
def test_train_refuses_a_foreign_side_file(train_root, tmp_path, capsys, monkeypatch, side):
    out = tmp_path / "new.pt"
    foreign = tmp_path / f"new.pt{side}"
    foreign.write_text('{"my": "data"}' if side.endswith("json") else "my state of mind\n")
    _no_work(monkeypatch)
    kind = "training state" if side == ".state" else "training history"
    line = _refused(capsys, _train_args(train_root, out), foreign, f"is not an avo-xai {kind}")
    assert f"--out {out}: its " in line
    assert not out.exists()


def test_train_out_an_avo_xai_onnx_export_is_another_kind(train_root, onnx_export, tmp_path, capsys, monkeypatch):
    out = tmp_path / "x.pt"
    shutil.copy(onnx_export, out)
    _no_work(monkeypatch)
    _refused(capsys, _train_args(train_root, out), out, "holds an avo-xai ONNX export, not an avo-xai checkpoint")


def test_train_replaces_its_own_earlier_checkpoint_state_and_history(train_root, tiny_checkpoints, tmp_path,
                                                                    capsys):
    from avo_xai.models.vonet.checkpoint import load_checkpoint
    from avo_xai.training.trainer import read_state

    out = tmp_path / "x.pt"
    shutil.copy(tiny_checkpoints["avo"], out)
    # the side files of an earlier round as earlier versions wrote them (no marker): still avo-xai's
    state = {k: 0 for k in ("epoch", "best", "best_epoch", "since_best")}
    torch.save({**state, "settings": {}, "model": {}, "optimizer": {}, "history": [],
                "torch_rng": torch.get_rng_state()}, tmp_path / "x.pt.state")
    (tmp_path / "x.pt.history.json").write_text(json.dumps([{"epoch": 1, "train_loss": 1.0, "val_loss": 2.0,
                                                             "seconds": 3.0}]))
    old = _digest(out)
    assert _cli(*_train_args(train_root, out)) == 0, capsys.readouterr().err
    assert _digest(out) != old and load_checkpoint(out).provenance["epochs"] == 1
    assert read_state(tmp_path / "x.pt.state")["format"] == _fs.TRAINING_STATE_FORMAT
    history = json.loads((tmp_path / "x.pt.history.json").read_text())
    assert history[_fs.OUTPUT_KEY] == "training-history" and [h["epoch"] for h in history["history"]] == [1]
    assert {file_kind(tmp_path / n) for n in ("x.pt", "x.pt.state", "x.pt.history.json")} == \
        {"checkpoint", "training-state", "training-history"}
    # a second round over this run's own files, and --resume on them, both work
    assert _cli(*_train_args(train_root, out)) == 0, capsys.readouterr().err
    resumable = torch.load(tmp_path / "x.pt.state", weights_only=True)
    resumable["settings"]["epochs"] = 2  # as if the run had asked for two epochs and stopped after one
    torch.save(resumable, tmp_path / "x.pt.state")
    assert _cli(*_train_args(train_root, out, "--epochs", "2", "--resume")) == 0, capsys.readouterr().err
    assert len(json.loads((tmp_path / "x.pt.history.json").read_text())["history"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.pt", "x.pt.history.json", "x.pt.state"]


# -- export: the ONNX file ------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["mine.onnx", "notes.md"])
def test_export_out_a_foreign_file_is_refused(tiny_checkpoints, tmp_path, capsys, monkeypatch, name):
    foreign = tmp_path / name
    if name.endswith(".onnx"):
        _foreign_onnx(foreign)
    else:
        foreign.write_text("# my notes\n\nnothing to do with ONNX\n")
    _no_work(monkeypatch)
    _refused(capsys, ["export", "--model", tiny_checkpoints["avo"], "--out", foreign], foreign,
             "is not an avo-xai ONNX export")
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporary or .onnx.data left


def test_export_replaces_its_own_export_and_refuses_a_checkpoint(tiny_checkpoints, onnx_export, tmp_path, capsys):
    import onnx

    out = tmp_path / "avo.onnx"
    shutil.copy(onnx_export, out)
    assert _cli("export", "--model", tiny_checkpoints["deepvo"], "--out", out) == 0, capsys.readouterr().err
    capsys.readouterr()
    assert _digest(out) != _digest(onnx_export)
    props = {p.key: p.value for p in onnx.load(out).metadata_props}
    assert props[_fs.OUTPUT_KEY] == "onnx" and file_kind(out) == "onnx"
    ckpt = tmp_path / "copy.pt"
    shutil.copy(tiny_checkpoints["avo"], ckpt)
    _refused(capsys, ["export", "--model", tiny_checkpoints["deepvo"], "--out", ckpt], ckpt,
             "holds an avo-xai checkpoint, not an avo-xai ONNX export")


# -- report: the HTML page and the PNG sheets ---------------------------------------------------------
def test_report_out_a_foreign_html_file_is_refused(loss_result, tmp_path, capsys):
    precious = tmp_path / "precious.html"
    precious.write_text("<!doctype html>\n<html><body><p>my own page</p></body></html>\n")
    _refused(capsys, ["report", "--from", loss_result, "--out", precious], precious, "is not an avo-xai HTML report")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["precious.html"]


def test_report_replaces_its_own_page_and_refuses_another_kind(loss_result, kitti_mini, tmp_path, capsys):
    page = tmp_path / "r.html"
    assert _cli("report", "--from", loss_result, "--out", page, "--title", "first") == 0
    assert file_kind(page) == "html-report" and page.read_text().startswith("<!doctype html>\n<!-- avo_xai_output")
    assert _cli("report", "--from", loss_result, "--out", page, "--title", "second") == 0
    assert "<title>second</title>" in page.read_text()
    capsys.readouterr()
    gt, est = _pose_files(tmp_path, kitti_mini)
    metrics = tmp_path / "m.html"  # a metrics file under an HTML name is still a metrics file
    assert _cli("metrics", "--gt", gt, "--est", est, "--json", metrics) == 0
    capsys.readouterr()
    _refused(capsys, ["report", "--from", loss_result, "--out", metrics], metrics,
             "holds an avo-xai metrics JSON file, not an avo-xai HTML report")


def test_report_png_sheets_never_go_over_a_foreign_folder_or_file(loss_result, tmp_path, capsys):
    folder = tmp_path / "sheets"
    folder.mkdir()
    (folder / "thesis.tex").write_text("years of work")
    assert _cli("report", "--from", loss_result, "--out", folder, "--format", "png") != 0
    assert "not an avo-xai result" in one_error_line(capsys.readouterr().err)
    assert (folder / "thesis.tex").read_text() == "years of work"
    page = tmp_path / "r.html"
    assert _cli("report", "--from", loss_result, "--out", page) == 0
    before = _digest(page)
    assert _cli("report", "--from", loss_result, "--out", page, "--format", "png") != 0
    assert "is a file, not a folder" in one_error_line(capsys.readouterr().err)
    assert _digest(page) == before


# -- metrics: the JSON file ---------------------------------------------------------------------
def test_metrics_json_a_foreign_json_file_is_refused(kitti_mini, tmp_path, capsys, monkeypatch):
    gt, est = _pose_files(tmp_path, kitti_mini)
    foreign = tmp_path / "settings.json"
    foreign.write_text('{"theme": "dark"}\n')
    _no_work(monkeypatch)
    _refused(capsys, ["metrics", "--gt", gt, "--est", est, "--json", foreign], foreign,
             "is not an avo-xai metrics JSON file")


def test_metrics_json_replaces_its_own_file_and_refuses_a_training_history(kitti_mini, tmp_path, capsys):
    gt, est = _pose_files(tmp_path, kitti_mini)
    out = tmp_path / "m.json"
    # a metrics file of an earlier version (no marker) is still avo-xai's
    out.write_text(json.dumps({"gt_file": "a", "est_file": "b", "t_rel_percent": 1.0, "ate_rmse_m": 2.0}))
    assert _cli("metrics", "--gt", gt, "--est", est, "--json", out) == 0
    written = json.loads(out.read_text())
    assert written[_fs.OUTPUT_KEY] == "metrics-json" and written["gt_file"] == str(gt)
    capsys.readouterr()
    history = tmp_path / "x.pt.history.json"
    history.write_text(json.dumps({_fs.OUTPUT_KEY: "training-history", "history": []}))
    _refused(capsys, ["metrics", "--gt", gt, "--est", est, "--json", history], history,
             "holds an avo-xai training history, not an avo-xai metrics JSON file")


# -- the rule itself: recognised by metadata, written atomically, checked again at the rename ----------
def test_file_kind_reads_the_metadata_not_the_name(tiny_checkpoints, onnx_export, tmp_path):
    from avo_xai.models.vonet.checkpoint import FORMAT

    assert _fs.CHECKPOINT_FORMAT == FORMAT
    as_txt = tmp_path / "weights.txt"
    shutil.copy(tiny_checkpoints["avo"], as_txt)
    assert file_kind(as_txt) == "checkpoint"
    as_pt = tmp_path / "graph.pt"
    shutil.copy(onnx_export, as_pt)
    assert file_kind(as_pt) == "onnx"
    assert file_kind(_deepvo_pytorch_checkpoint(tmp_path / "d.pt")) is None
    assert file_kind(_foreign_onnx(tmp_path / "f.onnx")) is None
    html = tmp_path / "a.pt"
    html.write_text(_fs.mark_html("<!doctype html>\n<html></html>"))
    assert file_kind(html) == "html-report"
    for text in ("<!doctype html><p>avo_xai_output: html-report</p>", '{"avo_xai_output": "bogus"}', "[1, 2]",
                 "\x08\x01garbage"):
        (tmp_path / "t").write_text(text)
        assert file_kind(tmp_path / "t") is None, text


def test_save_checkpoint_and_export_step_refuse_a_foreign_file(tiny_checkpoints, tmp_path):
    from avo_xai.models.vonet.checkpoint import load_checkpoint, save_checkpoint
    from avo_xai.models.vonet.onnx import export_step

    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    model = ckpt.build_model()
    foreign = tmp_path / "theirs.pt"
    foreign.write_text("not mine")
    with pytest.raises(OutputError, match="is not an avo-xai checkpoint"):
        save_checkpoint(foreign, model, ckpt.target_mean, ckpt.target_cov, {})
    with pytest.raises(OutputError, match="is not an avo-xai ONNX export"):
        export_step(model, foreign)
    assert foreign.read_text() == "not mine"
    empty = tmp_path / "empty.pt"
    empty.touch()  # an empty file holds nothing to lose
    save_checkpoint(empty, model, ckpt.target_mean, ckpt.target_cov, {})
    assert file_kind(empty) == "checkpoint"


def test_atomic_file_checks_again_at_the_rename(tmp_path):
    out = tmp_path / "m.json"
    with pytest.raises(OutputError, match="is not an avo-xai metrics JSON file"):
        with atomic_file(out, kind="metrics-json") as fh:
            fh.write(json.dumps({_fs.OUTPUT_KEY: "metrics-json"}))
            out.write_text("written by someone else meanwhile")
    assert out.read_text() == "written by someone else meanwhile"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json"]  # the temporary is gone


def test_check_replaceable_file_refuses_every_existing_file_without_a_kind_and_dangling_links(tmp_path):
    f = tmp_path / "a.json"
    f.write_text(json.dumps({_fs.OUTPUT_KEY: "metrics-json"}))
    check_replaceable_file(f, "metrics-json")
    with pytest.raises(OutputError, match="exists; give a new file name"):
        check_replaceable_file(f, None)
    link = tmp_path / "link.pt"
    link.symlink_to(tmp_path / "missing.pt")
    with pytest.raises(OutputError, match="is a link to a missing file"):
        check_replaceable_file(link, "checkpoint")
    with pytest.raises(ValueError, match="unknown output file kind"):
        check_replaceable_file(f, "csv")
