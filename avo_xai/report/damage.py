"""Damage a report can do without: parts of a result folder that are broken but leave the rest
readable (a table over frames whose every value is NaN, edited frames that are missing or are not PNG
images, a missing ``intervals.csv``). ``avo-xai report --from`` warns of each on the command line
(one line naming the file) and shows the same sentence at the top of the page, and writes the
report of what the folder still holds. Damage that leaves a part unreadable (a table the report
needs that is missing or malformed) stays a one-line :class:`~avo_xai.errors.ResultError`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd

if TYPE_CHECKING:
    from avo_xai.report.folder import ResultFolder

RERUN = "rerun the command that wrote the folder"

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: the last 8 bytes of every complete PNG file: the IEND chunk's type and its CRC
PNG_END = b"IEND\xaeB`\x82"

#: the interval tables of a trust folder, which its intervals.csv gathers into one
INTERVAL_SOURCES = "*_summary.csv"


def nan_only(df: pd.DataFrame) -> bool:
    """True for a table with rows whose measured values (its float columns) are all NaN: keys
    such as model and frame may be there, but nothing was measured."""
    values = df.select_dtypes(include="float")
    return len(df) > 0 and values.shape[1] > 0 and bool(values.isna().all().all())


def over_frames(df: pd.DataFrame) -> bool:
    """A table of frames (a ``frame`` column) or of statistics over frames (a ``frames`` count
    that is not 0 everywhere): one of nothing but NaN is damaged. Other tables may be NaN by
    right (an evaluation's segment errors on a path shorter than 100 m)."""
    if "frame" in df.columns:
        return True
    return "frames" in df.columns and not bool((pd.to_numeric(df["frames"], errors="coerce") == 0).all())


def is_png(path: Path) -> bool:
    """Whether ``path`` starts and ends as a complete PNG file does (cheap: 16 bytes read)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(PNG_SIGNATURE))
            fh.seek(0, 2)
            if fh.tell() < len(PNG_SIGNATURE) + len(PNG_END):
                return False
            fh.seek(-len(PNG_END), 2)
            return head == PNG_SIGNATURE and fh.read() == PNG_END
    except OSError:
        return False


def survey(folder: ResultFolder) -> list[str]:
    """One sentence per damaged part of ``folder`` that its report can do without, each naming
    the file; none for a sound folder."""
    return [*_nan_tables(folder), *_edited_frames(folder), *_intervals(folder)]


def _nan_tables(folder: ResultFolder) -> list[str]:
    out = []
    for p in sorted(folder.path.glob("*.csv")):
        try:
            df = pd.read_csv(p)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError, OSError):
            continue  # unreadable: an error where the report reads it, nothing to say where it does not
        if over_frames(df) and nan_only(df):
            out.append(f"{p} holds no numbers (every value is NaN), so the report shows n/a where it reads it; "
                       f"{RERUN}")
    return out


def _written(record: dict) -> range | None:
    """The frames of an edit's record (``"written_frames": "A:B"``), or None."""
    text = record.get("written_frames")
    try:
        a, b = (int(v) for v in str(text).split(":"))
    except ValueError:
        return None
    return range(a, b) if 0 <= a < b else None


def _edited_frames(folder: ResultFolder) -> list[str]:
    """The edited frames a counterfactual folder lists in its manifest: there, and PNG images."""
    records = folder.manifest.get("interventions")
    records = [r for r in records if isinstance(r, dict) and isinstance(r.get("frames"), str)] \
        if isinstance(records, list) else []
    if not records:
        return []
    roots = {Path(r["frames"]).parts[0] for r in records if Path(r["frames"]).parts}
    if len(roots) == 1 and not (folder.path / next(iter(roots))).is_dir():
        names = ", ".join(str(r.get("name")) for r in records)
        return [f"{folder.path / next(iter(roots))} is missing: the edited frames of {names} are not in the folder; "
                f"{RERUN}"]
    out = []
    for r in records:
        d = folder.path / r["frames"]
        if not d.is_dir():
            out.append(f"{d} is missing: the edited frames of {r.get('name')} are not in the folder; {RERUN}")
            continue
        frames = _written(r)
        missing = [p for t in (frames or ()) for p in (d / f"{t:06d}.png", d / "changed" / f"{t:06d}.png")
                   if not p.is_file()]
        if missing:
            more = f" (and {len(missing) - 1} more of its frames and masks)" if len(missing) > 1 else ""
            out.append(f"{missing[0]} is missing{more}, though the manifest lists the edited frames "
                       f"{frames.start}:{frames.stop} of {r.get('name')}; {RERUN}")
        bad = [p for p in sorted(d.rglob("*.png")) if not is_png(p)]
        if bad:
            more = f" (and {len(bad) - 1} more under {d})" if len(bad) > 1 else ""
            out.append(f"{bad[0]} is not a PNG image{more}: the edited frames of {r.get('name')} are damaged; {RERUN}")
    return out


def _intervals(folder: ResultFolder) -> list[str]:
    """A trust folder's intervals.csv, there wherever its checks' summaries hold intervals."""
    if folder.kind.name != "trust" or (folder.path / "intervals.csv").is_file():
        return []
    sources = []
    for p in sorted(folder.path.glob(INTERVAL_SOURCES)):
        try:
            columns = pd.read_csv(p, nrows=0).columns
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError, OSError):
            continue
        if {"ci_low", "ci_high"} <= set(columns):
            sources.append(p.name)
    if not sources:
        return []
    return [f"{folder.path / 'intervals.csv'} is missing, though {', '.join(sources)} "
            f"{'holds' if len(sources) == 1 else 'hold'} intervals, so the report has no table of every interval; "
            f"{RERUN}"]


__all__ = ["is_png", "nan_only", "over_frames", "survey"]
