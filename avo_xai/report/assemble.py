"""Assemble several result folders into one report (HTML) or PNG figure sheets (300 dpi)."""

from __future__ import annotations

from pathlib import Path

from avo_xai._fs import atomic_dir, check_output_dir, check_output_file
from avo_xai.report.html import Section, key_values, render_report
from avo_xai.report.folder import Layout, ResultFolder
from avo_xai.results import build_manifest, write_manifest


def assemble(folders: list[str | Path], out: str | Path, fmt: str = "html", title: str = "avo-xai report") -> Path:
    """One report of ``folders``: ``report.html`` (at ``out`` when it ends in .html, else inside
    it) or a folder of 300 dpi PNG sheets (an avo-xai result of kind ``report``, with a manifest,
    so that a later run may replace it). The output never goes into or over a folder it reads."""
    if fmt not in ("html", "png"):
        raise ValueError(f"format must be html or png, not {fmt!r}")
    folders = [Path(f) for f in folders]
    parts = [ResultFolder(f) for f in folders]  # every manifest and kind checked before anything is written
    manifests = [part.manifest for part in parts]
    out = Path(out)
    if fmt == "html":
        target = out if out.suffix == ".html" else out / "report.html"
        check_output_file(target, folders)
        body = [Section("Contents", tables=[key_values({f"{k + 1}. {m['kind']}": str(f) for k, (f, m) in
                                                       enumerate(zip(folders, manifests))})])]
        # every section of every part, its frame viewer and animation included
        for k, part in enumerate(parts):
            body += part.sections(Layout(report_dir=target.parent.resolve(), viewer_id=f"frame-viewer-{k + 1}"))
        if target.parent != Path("."):
            target.parent.mkdir(parents=True, exist_ok=True)
        return render_report(target, title, body, subtitle=f"assembled from {len(folders)} result folders")
    import matplotlib.pyplot as plt

    check_output_dir(out, folders, kind="report")
    with atomic_dir(out) as tmp:
        for k, (part, m) in enumerate(zip(parts, manifests)):
            for name, fig in part.figures():
                fig.savefig(tmp / f"{k + 1:02d}_{m['kind']}_{name}.png", dpi=300, bbox_inches="tight")
                plt.close(fig)
        write_manifest(tmp, build_manifest("report", {"format": "png", "title": title},
                                           extra={"sources": [str(f) for f in folders]}))
    return out
