"""The layers hold (issue 23): the import-linter contract of .importlinter passes on the package
and fails on a copy with one upward import planted."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _lint(root: Path) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.is_file():
        pytest.fail(f"{exe} is missing: install the dev extra (pip install -e '.[dev]')")
    return subprocess.run([str(exe), "--config", str(root / ".importlinter")], cwd=root, capture_output=True,
                          text=True, timeout=300, env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})


def test_the_package_keeps_its_layers():
    out = _lint(REPO)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "1 kept, 0 broken" in out.stdout


@pytest.mark.parametrize("module, upward", [("geometry/__init__.py", "avo_xai.cli.main"),
                                            ("report/html.py", "avo_xai.analyses.saliency")])
def test_a_planted_upward_import_breaks_the_contract(tmp_path, module, upward):
    shutil.copytree(REPO / "avo_xai", tmp_path / "avo_xai", ignore=shutil.ignore_patterns("*.pt", "__pycache__"))
    shutil.copy(REPO / ".importlinter", tmp_path / ".importlinter")
    target = tmp_path / "avo_xai" / module
    target.write_text(target.read_text() + f"\n\ndef _planted():\n    import {upward}  # noqa: F401\n")
    out = _lint(tmp_path)
    assert out.returncode != 0 and "BROKEN" in out.stdout
    assert upward.rsplit(".", 1)[0] in out.stdout
