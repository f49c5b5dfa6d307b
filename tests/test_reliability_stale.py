"""Nothing stale, nothing silent (issue 22): what is read from the caches is checked before it is
used (a tampered entry is recomputed and counted as computed), a cache that cannot be written is
skipped with one warning, nothing writes into the cache folder, and the claims a run prints are
the ones it met."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from avo_xai.analyses.saliency import run_saliency
from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings
from avo_xai.attribution.result import FrameAttribution
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.errors import AvoXaiError
from avo_xai.models.vonet.checkpoint import load_checkpoint

from helpers import one_error_line

FRAMES = range(4, 7)
SETTINGS = AttributionSettings(steps=4, warn_above=float("inf"))


def _run(*args) -> int:
    return main([str(a) for a in args])


def _one_error_line(capsys) -> str:
    return one_error_line(capsys.readouterr().err)


def _saliency(kitti_mini, ckpt_path, cache):
    ckpt = load_checkpoint(ckpt_path)
    seq = KittiOdometry(kitti_mini).sequence("06")
    return run_saliency({"avo": (ckpt.build_model(), ckpt)}, seq, FRAMES, SETTINGS, cache=cache, progress=False)


def _entry(cache: AttributionCache, frame: int) -> Path:
    (path,) = cache.root.glob(f"*/{frame:06d}-*.npz")
    return path


def _rewrite(path: Path, **changes) -> None:
    fa = FrameAttribution.load(path)
    for k, v in changes.items():
        setattr(fa, k, v)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, prev=fa.prev.astype(np.float16), cur=fa.cur.astype(np.float16), scale=np.float64(1.0),
                            scalars=np.array([fa.frame, fa.f_input, fa.f_baseline, fa.delta, fa.steps, fa.seconds,
                                              fa.quadrature_error], np.float64))


TAMPER = {
    "NaN maps": lambda p, other: _rewrite(p, prev=np.full_like(FrameAttribution.load(p).prev, np.nan)),
    "inf scalars": lambda p, other: _rewrite(p, f_input=float("inf")),
    "maps of another size": lambda p, other: _rewrite(p, prev=np.zeros((3, 8, 8), np.float32),
                                                      cur=np.zeros((3, 8, 8), np.float32)),
    "truncated": lambda p, other: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "flipped bytes": lambda p, other: p.write_bytes(bytes(b ^ 0xFF for b in p.read_bytes())),
    "another frame's": lambda p, other: shutil.copyfile(other, p),
}


@pytest.mark.parametrize("case", sorted(TAMPER))
def test_a_tampered_entry_is_recomputed_and_counted_as_computed(case, kitti_mini, tiny_checkpoints, tmp_path,
                                                               computed):
    cache = AttributionCache(tmp_path / "cache")
    first = _saliency(kitti_mini, tiny_checkpoints["avo"], cache)
    good = {t: first.results["avo"].frame(t) for t in FRAMES}
    TAMPER[case](_entry(cache, 5), _entry(cache, 6))
    computed.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # recomputing is silent and right, not a warning
        second = _saliency(kitti_mini, tiny_checkpoints["avo"], cache)
    assert computed == [5]
    (shard,) = second.shards
    assert shard["computed"] == [5] and shard["cached"] == [4, 6]
    again = second.results["avo"].frame(5)
    assert np.isfinite(again.prev).all() and again.prev.shape == good[5].prev.shape
    np.testing.assert_allclose(again.f_input, good[5].f_input, rtol=1e-6)
    np.testing.assert_allclose(again.prev, good[5].prev, rtol=2e-3, atol=1e-3 * np.abs(good[5].prev).max())


def test_a_stored_state_of_the_wrong_shape_is_recomputed(kitti_mini, tiny_checkpoints, tmp_path):
    from avo_xai.attribution.shards import plan_context, plan_shards

    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    model = ckpt.build_model()
    seq = KittiOdometry(kitti_mini).sequence("06")
    cache = AttributionCache(tmp_path / "cache")
    shards = plan_shards(["avo"], "06", range(1, 15), 5)
    first = plan_context(model, ckpt, seq, shards, SETTINGS, cache=cache)
    for p in (cache.root / "states").glob("*.npz"):
        np.savez(p, s0=np.zeros((1, 3), np.float32), s1=np.zeros((1, 3), np.float32))
    second = plan_context(model, ckpt, seq, shards, SETTINGS, cache=cache)
    assert second.mode == "forward"  # recomputed, not "stored"
    for start in first.starts:
        a, b = first.starts[start].state, second.starts[start].state
        assert (a is None) == (b is None) and (a is None or all(np.array_equal(x, y) for x, y in zip(a, b)))


@pytest.mark.parametrize("what", ["attributions", "model folder", "states"])
def test_a_file_where_a_cache_folder_should_be_computes_without_caching(what, kitti_mini, tiny_checkpoints, tmp_path):
    root = tmp_path / "cache"
    cache = AttributionCache(root)
    if what == "attributions":
        root.parent.mkdir(parents=True, exist_ok=True)
        root.write_text("not a folder")
    else:
        _saliency(kitti_mini, tiny_checkpoints["avo"], AttributionCache(root))  # makes the folders
        target = next(p for p in root.iterdir() if p.is_dir() and p.name != "states") if what == "model folder" \
            else root / "states"
        shutil.rmtree(target)
        target.write_text("not a folder")
        for p in root.rglob("*.npz"):
            p.unlink()
    with pytest.warns(UserWarning, match="new attributions and states are not stored"):
        run = _saliency(kitti_mini, tiny_checkpoints["avo"], cache)
    assert len(run.results["avo"].frames) == len(FRAMES)


def test_a_folder_where_an_entry_should_be_leaves_no_temporary_file(kitti_mini, tiny_checkpoints, tmp_path):
    cache = AttributionCache(tmp_path / "cache")
    _saliency(kitti_mini, tiny_checkpoints["avo"], cache)
    entry = _entry(cache, 5)
    entry.unlink()
    entry.mkdir()
    with pytest.warns(UserWarning, match="new attributions and states are not stored"):
        _saliency(kitti_mini, tiny_checkpoints["avo"], cache)
    assert not list(cache.root.rglob("*.tmp*"))


def test_cache_folder_that_is_a_file_is_one_line(tmp_path, kitti_mini, tiny_checkpoints, capsys, monkeypatch):
    bad = tmp_path / "cachefile"
    bad.write_text("x")
    monkeypatch.setenv("AVO_XAI_CACHE", str(bad))
    rc = _run("saliency", "--seq", "07", "--frames", "1:3", "--models", tiny_checkpoints["avo"], "--steps", "4",
              "--out", tmp_path / "out")
    line = _one_error_line(capsys)
    assert rc == 1 and "is a file, not a folder" in line


def test_out_inside_the_cache_is_refused(tmp_path, kitti_mini, tiny_checkpoints, capsys, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    (tmp_path / "cache").mkdir()
    for out in (tmp_path / "cache" / "mine", tmp_path / "cache" / "segments" / "abc"):
        rc = _run("loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models",
                  tiny_checkpoints["avo"], "--out", out)
        line = _one_error_line(capsys)
        assert rc == 1 and "lies inside" in line and not out.exists()


# ----------------------------------------------------------------------------- claims


def test_tolerance_not_reached_is_said(kitti_mini, tiny_checkpoints, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    assert _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
                tiny_checkpoints["avo"], "--steps", "4", "--tolerance", "0", "--max-steps", "8",
                "--out", tmp_path / "a") == 0
    out = capsys.readouterr().out
    assert "NOT reached on 2 of 2 frames" in out and "bounded the estimated error" not in out
    assert _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
                tiny_checkpoints["avo"], "--steps", "4", "--tolerance", "0.5", "--max-steps", "4", "--rule", "nested",
                "--out", tmp_path / "b") == 0
    out = capsys.readouterr().out
    assert "could not be estimated on 2" in out and "worst nan" not in out


@pytest.mark.parametrize("args, words", [
    (["--tolerance", "nan"], "nan is not a number"),
    (["--steps", "50", "--max-steps", "10"], "--max-steps 10 is below --steps 50"),
    (["--device", ""], "not a device"),
    (["--device", "CPU"], "not a device"),
    (["--device", "cpu:1"], "not a device"),
])
def test_bad_numbers_and_devices_are_one_line(args, words, kitti_mini, tiny_checkpoints, tmp_path, capsys):
    rc = _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
              tiny_checkpoints["avo"], *args, "--out", tmp_path / "out")
    err = capsys.readouterr().err
    assert rc in (1, 2) and words in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("seq, words", [("06,06", "more than once"), ("00-99999999", "a range of 100000000"),
                                        ("06-05", "runs upwards")])
def test_sequence_lists_are_checked_before_use(seq, words, kitti_mini, tiny_checkpoints, tmp_path, capsys):
    rc = _run("saliency", "--seq", seq, "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
              tiny_checkpoints["avo"], "--out", tmp_path / "out")
    assert rc == 1 and words in _one_error_line(capsys)


def test_ig_settings_refuse_nan_in_the_api_too():
    with pytest.raises(AvoXaiError, match="--tolerance nan"):
        AttributionSettings(tolerance=float("nan"))


# ----------------------------------------------------------------------------- sizes


@pytest.mark.parametrize("option, value", [("--input-size", "1x1"), ("--input-size", "2x2"),
                                           ("--input-size", "99999x99999")])
def test_sizes_out_of_range_are_one_line(option, value, tmp_path, capsys):
    rc = _run("train", "--model", "avo", "--config", "tiny", option, value, "--epochs", "1", "--out", tmp_path / "m.pt")
    line = _one_error_line(capsys)
    assert rc == 1 and value in line and "must lie in" in line


def test_deepvo_pytorch_file_of_hollow_tensors_is_refused_without_allocating(tmp_path, kitti_mini, capsys):
    import torch

    from avo_xai.models.deepvo_pytorch import DeepVOPytorchNet

    state = DeepVOPytorchNet((64, 192), hidden=8, widths=(4,) * 9).state_dict()
    state["rnn.weight_hh_l0"] = torch.zeros(1).expand(4 * 200000, 200000)  # a 640 GB LSTM in bytes of nothing
    path = tmp_path / "hollow.model"
    torch.save(state, path)
    assert path.stat().st_size < 1_000_000
    rc = _run("loss", "--seq", "06", "--kitti-root", kitti_mini, "--models", f"deepvo-pytorch:{path}", "--out",
              tmp_path / "out")
    line = _one_error_line(capsys)
    assert rc == 1 and "claim more values than the file stores" in line


@pytest.mark.parametrize("spec, words", [("deepvo-pytorch:{p}:-5x10", "must be positive"),
                                         ("deepvo-pytorch:{p}:4096x2048", "G weights"),
                                         ("deepvo-pytorch:{p}:20000x20000", "is outside what avo-xai")])
def test_deepvo_pytorch_sizes_are_bounded(spec, words, tmp_path, kitti_mini, capsys):
    import torch

    from avo_xai.models.deepvo_pytorch import DeepVOPytorchNet

    path = tmp_path / "dv.model"  # conv6 as wide as the original's: its LSTM grows with the frame size
    torch.save(DeepVOPytorchNet((64, 192), hidden=128, widths=(4,) * 8 + (1024,)).state_dict(), path)
    rc = _run("loss", "--seq", "06", "--kitti-root", kitti_mini, "--models", spec.format(p=path), "--out",
              tmp_path / "out")
    line = _one_error_line(capsys)
    assert rc == 1 and words in line, line


def test_a_deeply_nested_class_map_is_one_line(tmp_path):
    from avo_xai.data.labels import LabelSet
    from avo_xai.models.segmenter import read_class_map
    from avo_xai.errors import DataError

    path = tmp_path / "deep.json"
    path.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(DataError, match="nested too deeply"):
        read_class_map(path)
    with pytest.raises(DataError, match="nested too deeply"):
        LabelSet.from_class_map(path)


@pytest.mark.parametrize("key", [4_000_000_000, 40_000_000_000, 10**18])
def test_a_huge_class_index_of_a_segmenter_is_one_line(key):
    from avo_xai.models.segmenter import cityscapes_lookup
    from avo_xai.errors import DataError

    with pytest.raises(DataError, match="beyond the 65536 classes"):
        cityscapes_lookup({0: "road", key: "car"})
