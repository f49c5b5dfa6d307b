"""Rendering the built-in data from a process that is still importing its main script."""

import multiprocessing

import pytest

from avo_xai.data.builtin import builtin_dir, ensure_builtin
from avo_xai.errors import DataError


def test_render_from_a_bootstrapping_worker_fails_with_the_fix(tmp_path, monkeypatch):
    # a spawn worker re-runs an unguarded script; rendering there would wait forever on the lock
    # the parent holds, so it must fail at once and say how to guard the script
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(multiprocessing.current_process(), "_inheriting", True, raising=False)
    with pytest.raises(DataError, match="__name__"):
        ensure_builtin(["04"], progress=False)
    assert not (builtin_dir() / ".lock").exists()  # it never reached the lock
