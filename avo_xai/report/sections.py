"""Report sections and figures of any result folder, rebuilt from its files alone (never from
live objects), so that every command's own report and ``avo-xai report --from`` show the same
thing without recomputing. Each kind declares how its folder reads
(:class:`~avo_xai.results.ResultKind`, beside its analysis); this module dispatches to it."""

from __future__ import annotations

from pathlib import Path

from avo_xai.report.folder import INTERVALS_NOTE, Layout, ResultFolder, difference_sentence
from avo_xai.report.html import Section


def sections(folder: str | Path, compact: bool = False, layout: Layout | None = None) -> list[Section]:
    """The report sections of a result folder, laid out by ``layout`` (or ``compact``)."""
    return ResultFolder(folder).sections(layout or Layout(compact=compact))


def figures(folder: str | Path) -> list[tuple[str, object]]:
    """(name, matplotlib figure) pairs of a result folder; a damaged folder raises
    :class:`~avo_xai.errors.ResultError` naming the file."""
    return ResultFolder(folder).figures()


__all__ = ["INTERVALS_NOTE", "Layout", "difference_sentence", "figures", "sections"]
