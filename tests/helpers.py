"""Small assertions several test files share."""

from __future__ import annotations

#: what progress bars and notes print on stderr beside an error
_CHATTER = ("frame/s", "pair/s", "it/s", "note:", "avo-xai: no --kitti-root")


def one_error_line(err: str) -> str:
    """The error line of a CLI run's stderr, asserting that it is the only line besides progress
    bars (tqdm redraws with carriage returns) and notes, and that no traceback was printed."""
    lines = [ln for ln in err.replace("\r", "\n").splitlines()
             if ln.strip() and not any(c in ln for c in _CHATTER)]
    assert "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("avo-xai: error: "), lines
    return lines[0]


def cli(*args) -> int:
    """Run the avo-xai command line in this process; returns its exit code."""
    from avo_xai.cli.main import main

    return main([str(a) for a in args])


def write_module(folder, name: str, body: str):
    """Write a Python file (a user's model, a family's script) from an indented text block."""
    import textwrap

    path = folder / name
    path.write_text(textwrap.dedent(body))
    return path
