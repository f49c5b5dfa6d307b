"""Assemble several result folders into one report (HTML) or PNG figure sheets (300 dpi)."""

from __future__ import annotations

import warnings
from pathlib import Path

from avo_xai._fs import atomic_dir, atomic_file, check_output_dir, check_output_file, mark_html
from avo_xai.report.damage import survey
from avo_xai.report.html import Section, key_values, render_page
from avo_xai.report.folder import Layout, ResultFolder
from avo_xai.results import build_manifest, write_manifest


def assemble(folders: list[str | Path], out: str | Path, fmt: str = "html", title: str = "avo-xai report") -> Path:
    """One report of ``folders``: ``report.html`` (at ``out`` when it ends in .html, else inside
    it) or a folder of 300 dpi PNG sheets (an avo-xai result of kind ``report``, with a manifest,
    so that a later run may replace it). The output never goes into or over a folder it reads,
    and an existing HTML file is replaced only when it is an avo-xai report (its marker comment).
    A part damaged in a way the report can do without (:mod:`avo_xai.report.damage`) is a
    warning naming the file, and in the page a banner; the rest is written as it is."""
    if fmt not in ("html", "png"):
        raise ValueError(f"format must be html or png, not {fmt!r}")
    folders = [Path(f) for f in folders]
    parts = [ResultFolder(f) for f in folders]  # every manifest and kind checked before anything is written
    manifests = [part.manifest for part in parts]
    out = Path(out)
    if fmt == "html":
        target = out if out.suffix == ".html" else out / "report.html"
        check_output_file(target, folders, kind="html-report")  # an earlier avo-xai report, or nothing
        body = [Section("Contents", tables=[key_values({f"{k + 1}. {m['kind']}": str(f) for k, (f, m) in
                                                       enumerate(zip(folders, manifests))})])]
        damage = _warn_of_damage(parts)
        # every section of every part, its frame viewer and animation included
        for k, part in enumerate(parts):
            found = part.sections(Layout(report_dir=target.parent.resolve(), viewer_id=f"frame-viewer-{k + 1}"))
            if found and damage[k]:
                found[0].banners = [*damage[k], *found[0].banners]
            body += found
        page = mark_html(render_page(title, body, subtitle=f"assembled from {len(folders)} result folders"))
        with atomic_file(target, "w", encoding="utf-8", kind="html-report", what="--out") as fh:
            fh.write(page)
        return target
    import matplotlib.pyplot as plt

    check_output_dir(out, folders, kind="report")
    damage = _warn_of_damage(parts)
    with atomic_dir(out) as tmp:
        for k, (part, m) in enumerate(zip(parts, manifests)):
            with warnings.catch_warnings():
                if damage[k]:  # matplotlib's notes on the empty plots of a damaged table: said above
                    warnings.filterwarnings("ignore", message="No artists with labels")
                figures = part.figures()
            for name, fig in figures:
                fig.savefig(tmp / f"{k + 1:02d}_{m['kind']}_{name}.png", dpi=300, bbox_inches="tight")
                plt.close(fig)
        write_manifest(tmp, build_manifest("report", {"format": "png", "title": title},
                                           extra={"sources": [str(f) for f in folders]}))
    return out


def _warn_of_damage(parts: list[ResultFolder]) -> list[list[str]]:
    """Each part's damage the report can do without, each sentence a warning (one line)."""
    found = [survey(part) for part in parts]
    for sentences in found:
        for sentence in sentences:
            warnings.warn(sentence, stacklevel=3)
    return found
