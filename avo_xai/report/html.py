"""Self-contained HTML reports: one jinja2 template, sections of text, tables and figures, with
every image embedded as a data URI so that the file opens anywhere without a server.

A section may carry a :class:`Viewer` (a frame-by-frame browser, see
:mod:`avo_xai.report.frame_viewer`) and banners, sentences shown at the top of the report. The
page runs no script but the viewer's own inline one, which a Content-Security-Policy hash pins."""

from __future__ import annotations

import base64
import hashlib
import html
import io
from dataclasses import dataclass, field
from pathlib import Path

import jinja2
import markupsafe
import pandas as pd

from avo_xai import __version__
from avo_xai._fs import atomic_file

_ENV = jinja2.Environment(loader=jinja2.PackageLoader("avo_xai.report", "templates"),
                          autoescape=jinja2.select_autoescape(["html", "j2"]))


def _csp_hash(script: str) -> markupsafe.Markup:
    """The Content-Security-Policy source that allows exactly this inline script (base64 and
    quotes only, so safe in the attribute as it is)."""
    digest = base64.b64encode(hashlib.sha256(str(script).encode("utf-8")).digest()).decode("ascii")
    return markupsafe.Markup(f"'sha256-{digest}'")


_ENV.filters["csp_hash"] = _csp_hash


@dataclass
class Figure:
    src: str  # data URI
    caption: str = ""


@dataclass
class Table:
    """A table of a section. ``plot`` (a data URI): a small figure of the table shown above it;
    ``collapsed``: the table folds into a closed ``<details>`` whose line reads ``summary`` (a
    long per-frame table, below its plot). Every table scrolls sideways inside its own box."""

    html: str
    caption: str = ""
    plot: str = ""
    plot_caption: str = ""
    collapsed: bool = False
    summary: str = ""


@dataclass
class Viewer:
    """A frame-by-frame panel browser: the template draws its controls, the inline script reads
    ``data`` (JSON, embedded safely) and drives them."""

    id: str  # unique in the page (radio-button group names, the data element)
    data: dict  # frames, maps {name: {label, srcs}}, default_map, columns, rows (see frame_viewer)
    caption: str = ""


@dataclass
class Section:
    title: str
    text: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    links: list[tuple[str, str]] = field(default_factory=list)  # (text, relative href)
    banners: list[str] = field(default_factory=list)  # warnings shown at the top of the report
    viewer: Viewer | None = None


def png_data_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def figure_to_png(fig, dpi: int = 110, tight: bool = True) -> bytes:
    """A matplotlib figure as PNG bytes (the figure is closed); ``tight`` crops it to what it
    draws (one more drawing of the figure: a figure laid out to its edges needs none)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight" if tight else None)
    plt.close(fig)
    return buf.getvalue()


def table(df: pd.DataFrame, caption: str = "", float_format: str = "{:.4g}", index: bool = True) -> Table:
    fmt = (lambda v: float_format.format(v)) if float_format else None
    return Table(html=df.to_html(index=index, float_format=fmt, na_rep="n/a", border=0, classes="data",
                                 escape=True), caption=caption)


def frame_href(frame: int) -> str:
    """The in-page link that selects ``frame`` in the report's frame viewer."""
    return f"#frame-{int(frame)}"


def linked_table(df: pd.DataFrame, caption: str = "", float_format: str = "{:.4g}",
                 link_columns: tuple[str, ...] = ("frame",)) -> Table:
    """A table like :func:`table` (without index) whose ``link_columns`` cells link to their
    frame in the viewer; every other cell and header is escaped."""
    cells = df.copy()
    fmt = (lambda v: float_format.format(v)) if float_format else str

    def cell(v) -> str:
        if v is None or (not isinstance(v, str) and pd.isna(v)):
            return "n/a"
        if isinstance(v, float):
            return html.escape(fmt(v))
        return html.escape(str(v))

    def link(v) -> str:
        if v is None or pd.isna(v):
            return "n/a"
        return f'<a href="{frame_href(int(v))}">{int(v)}</a>'

    for c in cells.columns:
        cells[c] = [link(v) if c in link_columns else cell(v) for v in cells[c]]
    cells = cells.astype(object)
    cells.columns = [html.escape(str(c)) for c in cells.columns]
    return Table(html=cells.to_html(index=False, border=0, classes="data", escape=False, na_rep="n/a"),
                 caption=caption)


def key_values(pairs: dict, caption: str = "") -> Table:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in pairs.items())
    return Table(html=f'<table class="kv">{rows}</table>', caption=caption)


def render_page(title: str, sections: list[Section], subtitle: str = "") -> str:
    """The report's HTML: banners of every section first (each once), then the sections; the
    viewer's script only when a section has a viewer."""
    banners = list(dict.fromkeys(b for s in sections for b in s.banners))
    return _ENV.get_template("report.html.j2").render(
        title=title, subtitle=subtitle, sections=sections, banners=banners, version=__version__,
        has_viewer=any(s.viewer is not None for s in sections))


def render_report(path: str | Path, title: str, sections: list[Section], subtitle: str = "") -> Path:
    """Write a report atomically."""
    page = render_page(title, sections, subtitle)
    path = Path(path)
    with atomic_file(path, "w", encoding="utf-8") as fh:
        fh.write(page)
    return path
