"""Self-contained HTML reports: one jinja2 template, sections of text, tables and figures, with
every image embedded as a data URI so that the file opens anywhere without a server."""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass, field
from pathlib import Path

import jinja2
import pandas as pd

from avo_xai import __version__
from avo_xai._fs import atomic_file

_ENV = jinja2.Environment(loader=jinja2.PackageLoader("avo_xai.report", "templates"),
                          autoescape=jinja2.select_autoescape(["html", "j2"]))


@dataclass
class Figure:
    src: str  # data URI
    caption: str = ""


@dataclass
class Table:
    html: str
    caption: str = ""


@dataclass
class Section:
    title: str
    text: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    links: list[tuple[str, str]] = field(default_factory=list)  # (text, relative href)


def png_data_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def figure_to_png(fig, dpi: int = 110) -> bytes:
    """A matplotlib figure as PNG bytes (the figure is closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def table(df: pd.DataFrame, caption: str = "", float_format: str = "{:.4g}", index: bool = True) -> Table:
    fmt = (lambda v: float_format.format(v)) if float_format else None
    return Table(html=df.to_html(index=index, float_format=fmt, na_rep="n/a", border=0, classes="data",
                                 escape=True), caption=caption)


def key_values(pairs: dict, caption: str = "") -> Table:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in pairs.items())
    return Table(html=f'<table class="kv">{rows}</table>', caption=caption)


def render_report(path: str | Path, title: str, sections: list[Section], subtitle: str = "") -> Path:
    """Write a report atomically."""
    page = _ENV.get_template("report.html.j2").render(title=title, subtitle=subtitle, sections=sections,
                                                      version=__version__)
    path = Path(path)
    with atomic_file(path, "w", encoding="utf-8") as fh:
        fh.write(page)
    return path
