"""The attribution cache is content-addressed (issue 13): a frame whose input changed (the pair
or any earlier frame, which the LSTM state depends on) is recomputed, never served stale, and
the same frames at another path still hit."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from avo_xai.analyses.saliency import run_saliency
from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.attribution.result import AttributionResult, FrameAttribution
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.models.vonet.checkpoint import load_checkpoint

FRAMES = range(6, 9)  # the stack holds frames 0..8; everything stays within 1:12
SETTINGS = AttributionSettings(steps=4, warn_above=float("inf"))  # untrained models: no completeness warnings


@pytest.fixture
def root(kitti_mini, tmp_path):
    """A private copy of the real KITTI fixture, free to be modified."""
    dst = tmp_path / "kitti"
    shutil.copytree(kitti_mini, dst)
    return dst


def _invert(root, frame: int) -> None:
    path = root / "sequences" / "06" / "image_0" / f"{frame:06d}.png"
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None
    assert cv2.imwrite(str(path), 255 - img)


def _saliency(root, ckpt_path, cache) -> AttributionResult:
    ckpt = load_checkpoint(ckpt_path)
    models = {"avo": (ckpt.build_model(), ckpt)}
    seq = KittiOdometry(root).sequence("06")
    return run_saliency(models, seq, FRAMES, SETTINGS, cache=cache, progress=False).results["avo"]


def _stored(fa: FrameAttribution, tmp_path) -> FrameAttribution:
    """``fa`` as the cache stores it (float16 relative to the frame's largest value)."""
    p = tmp_path / f"stored-{fa.frame}.npz"
    fa.save(p)
    return FrameAttribution.load(p)


def _same(a: FrameAttribution, b: FrameAttribution) -> bool:
    return (a.frame == b.frame and np.array_equal(a.prev, b.prev) and np.array_equal(a.cur, b.cur)
            and a.f_input == b.f_input and a.f_baseline == b.f_baseline)


def test_unchanged_frames_all_hit_with_identical_maps(root, tiny_checkpoints, tmp_path, computed):
    cache = AttributionCache(tmp_path / "c")
    first = _saliency(root, tiny_checkpoints["avo"], cache)
    assert computed == [6, 7, 8] and (cache.hits, cache.misses) == (0, 3)
    computed.clear()
    again = _saliency(root, tiny_checkpoints["avo"], cache)
    assert computed == [] and cache.hits == 3
    for a, b in zip(first.frames, again.frames):
        assert _same(_stored(a, tmp_path), b)


def test_changed_frame_inside_range_recomputes_it_and_every_later_frame(root, tiny_checkpoints, tmp_path,
                                                                         computed):
    cache = AttributionCache(tmp_path / "c")
    stale = _saliency(root, tiny_checkpoints["avo"], cache)
    _invert(root, 7)
    computed.clear()
    hits0 = cache.hits
    rerun = _saliency(root, tiny_checkpoints["avo"], cache)
    # frame 6 (pair 5-6, state from frames 0..5) is untouched; 7 is in the pair of 7 and 8 and
    # in the state before 8
    assert computed == [7, 8]
    assert cache.hits - hits0 == 1
    assert _same(rerun.frames[0], _stored(stale.frames[0], tmp_path))
    fresh = _saliency(root, tiny_checkpoints["avo"], None)
    for a, b in zip(rerun.frames[1:], fresh.frames[1:]):
        assert _same(a, b)
    for a, b in zip(rerun.frames[1:], stale.frames[1:]):  # the stale maps really were wrong
        assert not np.allclose(a.cur, b.cur)


def test_changed_frame_before_range_recomputes_the_whole_range(root, tiny_checkpoints, tmp_path, computed):
    cache = AttributionCache(tmp_path / "c")
    _saliency(root, tiny_checkpoints["avo"], cache)
    _invert(root, 3)  # outside every pair, but part of the LSTM state before 6, 7 and 8
    computed.clear()
    hits0 = cache.hits
    rerun = _saliency(root, tiny_checkpoints["avo"], cache)
    assert computed == [6, 7, 8] and cache.hits == hits0
    fresh = _saliency(root, tiny_checkpoints["avo"], None)
    for a, b in zip(rerun.frames, fresh.frames):
        assert _same(a, b)


def test_same_frames_at_another_path_hit(root, tiny_checkpoints, tmp_path, computed):
    cache = AttributionCache(tmp_path / "c")
    first = _saliency(root, tiny_checkpoints["avo"], cache)
    elsewhere = shutil.copytree(root, tmp_path / "moved")
    computed.clear()
    again = _saliency(elsewhere, tiny_checkpoints["avo"], cache)
    assert computed == [] and cache.hits == 3
    for a, b in zip(first.frames, again.frames):
        assert _same(_stored(a, tmp_path), b)


def test_other_checkpoint_or_settings_miss(root, tiny_checkpoints, tmp_path, computed):
    cache = AttributionCache(tmp_path / "c")
    _saliency(root, tiny_checkpoints["avo"], cache)
    seq = KittiOdometry(root).sequence("06")
    ckpt = load_checkpoint(tiny_checkpoints["avo"])
    stack = FrameStack.load(seq, range(FRAMES.stop), ckpt.input_size, progress=False)
    computed.clear()
    other = AttributionSettings(steps=5, warn_above=float("inf"))
    SequenceExplainer(ckpt.build_model(), ckpt, other).explain(stack, FRAMES, cache=cache, progress=False)
    assert computed == [6, 7, 8]
    ckpt.sha256 = None  # weights without a file hash cannot be told apart: never cached
    computed.clear()
    hits0 = cache.hits
    for _ in range(2):
        SequenceExplainer(ckpt.build_model(), ckpt, SETTINGS).explain(stack, FRAMES, cache=cache, progress=False)
    assert computed == [6, 7, 8] * 2 and cache.hits == hits0


def test_running_hash_covers_every_frame_up_to_t(root, tiny_checkpoints):
    seq = KittiOdometry(root).sequence("06")
    stack = FrameStack.load(seq, range(9), (32, 104), progress=False)
    data = stack.data.copy()
    data[5] = 255 - data[5]
    changed = FrameStack(sequence=seq, frames=stack.frames, size=stack.size, data=data)
    for t in range(9):
        assert (stack.running_hash(t) == changed.running_hash(t)) == (t < 5)
    assert stack.mirrored().running_hash(1) != stack.running_hash(1)
    with pytest.raises(ValueError):
        stack.running_hash(9)


def test_cli_rerun_after_frames_changed_recomputes(root, tiny_checkpoints, tmp_path, monkeypatch, capsys):
    """The issue's scenario through the CLI: the rerun after a change in place reports only the
    untouched frames as cached and writes the maps a --no-cache run writes."""
    from avo_xai.cli.main import main

    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))  # the CLI's cache root

    def saliency(out, *extra):
        rc = main(["saliency", "--seq", "06", "--frames", "6:9", "--kitti-root", str(root), "--models",
                   str(tiny_checkpoints["avo"]), "--steps", "4", "--out", str(tmp_path / out), *extra])
        captured = capsys.readouterr()
        assert rc == 0, captured.err
        return captured.out, AttributionResult.load(tmp_path / out / "avo:avo-tiny")

    saliency("first")
    text, _ = saliency("second")
    assert "3 frames came from the attribution cache" in text
    _invert(root, 7)
    text, cached = saliency("third")
    assert "1 frames came from the attribution cache" in text
    _, fresh = saliency("fresh", "--no-cache")
    assert all(_same(a, b) for a, b in zip(cached.frames, fresh.frames))
