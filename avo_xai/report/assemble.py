"""Assemble several result folders into one report (HTML) or PNG figure sheets (300 dpi)."""

from __future__ import annotations

from pathlib import Path

from avo_xai._fs import atomic_dir
from avo_xai.report.html import Section, key_values, render_report
from avo_xai.report.sections import figures, sections
from avo_xai.results import read_manifest

KINDS = ("saliency", "loss", "consistency", "evaluate")


def assemble(folders: list[str | Path], out: str | Path, fmt: str = "html", title: str = "avo-xai report") -> Path:
    folders = [Path(f) for f in folders]
    manifests = [read_manifest(f, KINDS) for f in folders]  # all checked before anything is written
    out = Path(out)
    if fmt == "html":
        target = out if out.suffix == ".html" else out / "report.html"
        body = [Section("Contents", tables=[key_values({f"{k + 1}. {m['kind']}": str(f) for k, (f, m) in
                                                       enumerate(zip(folders, manifests))})])]
        for f in folders:
            body += sections(f, compact=True)
        if target.parent != Path("."):
            target.parent.mkdir(parents=True, exist_ok=True)
        return render_report(target, title, body, subtitle=f"assembled from {len(folders)} result folders")
    if fmt == "png":
        with atomic_dir(out) as tmp:
            for k, f in enumerate(folders):
                for name, fig in figures(f):
                    fig.savefig(tmp / f"{k + 1:02d}_{read_manifest(f)['kind']}_{name}.png", dpi=300,
                                bbox_inches="tight")
                    import matplotlib.pyplot as plt

                    plt.close(fig)
        return out
    raise ValueError(f"format must be html or png, not {fmt!r}")
