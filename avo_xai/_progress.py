"""Progress bars that suit where they run: widgets in Jupyter when ipywidgets is installed,
plain text bars otherwise (tqdm.auto would warn "IProgress not found" in a bare kernel)."""

from __future__ import annotations


def _pick():
    try:
        from IPython import get_ipython

        shell = get_ipython()
        if shell is not None and shell.__class__.__name__ == "ZMQInteractiveShell":
            import ipywidgets  # noqa: F401
            from tqdm.notebook import tqdm as bar

            return bar
    except Exception:  # no IPython, no widgets: text bars
        pass
    from tqdm.std import tqdm as bar

    return bar


tqdm = _pick()
