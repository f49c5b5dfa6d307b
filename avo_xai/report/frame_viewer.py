"""The report's frame viewer: every frame's panel of a saliency result reachable in its HTML
report (a slider, previous/next buttons, the arrow keys, ``#frame-N`` links), with a toggle
between the maps rendered (magnitude, signed) and the current frame's table rows.

The panels are listed by ``frames.json`` in the result folder::

    {"frames": [1, 2], "models": ["avo", "deepvo"], "default_map": "combined",
     "maps": {"combined": "panels/{frame:06d}.png", "signed": "panels-signed/{frame:06d}.png"}}

Folders written before it existed are read from ``panels/*.png`` (one map, the manifest's
``parameters["map"]``). A short run's panels are embedded in the report as JPEG data URIs, so
that the file stands alone; when they would take more than :data:`EMBED_BUDGET` bytes the report
references the PNG files beside it instead (relative paths, loaded only when the slider reaches
them), so that a long run's report stays small.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from urllib.parse import quote

import cv2
import pandas as pd

from avo_xai._opencv import read_image
from avo_xai._progress import tqdm
from avo_xai.errors import ResultError
from avo_xai.report.html import Figure, Section, Table, Viewer, figure_to_png, linked_table, png_data_uri

FRAMES_FILE = "frames.json"

#: the most bytes of embedded panels (base64 JPEG, every map) a report carries; past it the
#: report references the panel files beside it instead
EMBED_BUDGET = 25_000_000

#: the largest animation file embedded in a report; a larger one is linked beside it
ANIMATION_BUDGET = 10_000_000

#: JPEG quality of embedded panels (the PNG files at native resolution stay as they are)
JPEG_QUALITY = 85

#: embedded panels wider than this are shrunk to it (twice the page's width, for sharp display
#: on high-density screens); the PNG files keep the native resolution
EMBED_MAX_WIDTH = 2400

#: the most rows a per-frame table shows in the report; a longer one stays a CSV file beside it
#: (the viewer still shows each frame's rows)
PER_FRAME_ROWS = 600

#: resolution of the small plot above a per-frame table
PLOT_DPI = 90

#: what the map toggle calls each map
MAP_LABELS = {"combined": "magnitude", "prev": "magnitude (previous frame)",
              "cur": "magnitude (current frame)", "signed": "signed"}

_RERUN = "rerun the command that wrote the folder"

# the per-frame columns the viewer shows under the panel, from each table that has them
_COMPLETENESS_COLUMNS = ("F(x)", "sum(attr)", "completeness", "covered_share")
_PREDICTION_COLUMNS = ("est_speed_m", "gt_speed_m", "speed_error_m", "est_yaw_rate_deg", "gt_yaw_rate_deg",
                       "yaw_error_deg")
PREDICTION_FILE = "prediction.csv"
PREDICTION_COLUMNS = ("model", "frame", "est_speed_m", "gt_speed_m", "speed_error_m", "est_yaw_rate_deg",
                      "gt_yaw_rate_deg", "yaw_error_deg", "trans_error_m", "rot_error_deg")


@dataclass(frozen=True)
class FrameIndex:
    """The frames of a saliency result and where each map's panel of each frame lies."""

    frames: tuple[int, ...]
    models: tuple[str, ...]
    maps: dict[str, str]  # map name -> path pattern relative to the folder, with {frame}
    default_map: str
    source: Path  # frames.json, or the panels/ folder of an older result

    def panel(self, folder: str | Path, name: str, frame: int) -> Path:
        """The panel file of map ``name`` for ``frame``."""
        return Path(folder) / self.maps[name].format(frame=frame)


def _bad(path: Path, what: str) -> ResultError:
    return ResultError(f"{path} {what}; {_RERUN}")


def _pattern(path: Path, name, pattern) -> str:
    """A map's path pattern, checked: text, relative, inside the folder, with a {frame} field."""
    if not isinstance(name, str) or not name or not isinstance(pattern, str) or not pattern:
        raise _bad(path, "has a map entry that is not a name and a path pattern")
    parts = PurePosixPath(pattern.replace("\\", "/")).parts
    if pattern.startswith(("/", "\\")) or ".." in parts or ":" in (parts[0] if parts else ""):
        raise _bad(path, f"gives map {name!r} the path {pattern!r}, which leaves the result folder")
    try:
        a, b = pattern.format(frame=1), pattern.format(frame=2)
    except (KeyError, IndexError, ValueError, AttributeError) as err:
        raise _bad(path, f"gives map {name!r} the path pattern {pattern!r}, which does not format with a "
                         f"frame number ({type(err).__name__}: {err})") from None
    if a == b:
        raise _bad(path, f"gives map {name!r} the path pattern {pattern!r} without a {{frame}} field")
    return pattern


def _from_json(folder: Path, path: Path) -> FrameIndex:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        raise _bad(path, f"is not valid JSON ({err})") from None
    except OSError as err:
        raise _bad(path, f"cannot be read ({err.strerror or err})") from None
    if not isinstance(value, dict):
        raise _bad(path, f"holds a JSON {type(value).__name__}, not an object with frames, models and maps")
    frames = value.get("frames")
    if (not isinstance(frames, list) or not frames
            or not all(isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in frames)):
        raise _bad(path, "has no 'frames' list of frame numbers (non-negative integers)")
    if len(set(frames)) != len(frames):
        raise _bad(path, "lists a frame twice in 'frames'")
    models = value.get("models", [])
    if not isinstance(models, list) or not all(isinstance(m, str) for m in models):
        raise _bad(path, "has a 'models' entry that is not a list of model names")
    maps = value.get("maps")
    if not isinstance(maps, dict) or not maps:
        raise _bad(path, "has no 'maps' object of map names and panel path patterns")
    maps = {name: _pattern(path, name, pattern) for name, pattern in maps.items()}
    default = value.get("default_map", "combined" if "combined" in maps else next(iter(maps)))
    if default not in maps:
        raise _bad(path, f"names the default map {default!r}, which is not among its maps ({', '.join(maps)})")
    return FrameIndex(tuple(frames), tuple(models), maps, default, path)


def read_frame_index(folder: str | Path, check_files: bool = True) -> FrameIndex:
    """The frame index of a saliency result folder (``frames.json``). A missing or damaged
    ``frames.json``, or (``check_files``) a panel it lists that is missing, raises
    :class:`ResultError` naming the file."""
    folder = Path(folder)
    path = folder / FRAMES_FILE
    if not path.exists():
        raise ResultError(f"{path} is missing, so {folder} is an incomplete result; {_RERUN}")
    index = _from_json(folder, path)
    if check_files:
        missing = [index.panel(folder, name, t) for name in index.maps for t in index.frames
                   if not index.panel(folder, name, t).is_file()]
        if missing:
            more = f" (and {len(missing) - 1} more panels)" if len(missing) > 1 else ""
            raise ResultError(f"{missing[0]} is missing{more} though {index.source} lists it, so {folder} is an "
                              f"incomplete result; {_RERUN}")
    return index


# -- per-frame tables -------------------------------------------------------------------------------
def _read_table(folder: Path, name: str, columns: tuple[str, ...], numeric: tuple[str, ...]) -> pd.DataFrame | None:
    """An optional table of the folder, checked like the report's other tables."""
    p = folder / name
    if not p.is_file():
        return None
    try:
        df = pd.read_csv(p)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ResultError(f"{p} is not a readable CSV table ({first}); {_RERUN}") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ResultError(f"{p} lacks the column{'s' if len(missing) > 1 else ''} {', '.join(missing)}; {_RERUN}")
    for c in numeric:
        if len(df) and not pd.api.types.is_numeric_dtype(df[c]):
            raise ResultError(f"{p} has non-numbers in column {c}; {_RERUN}")
    return df


def read_prediction(folder: str | Path) -> pd.DataFrame | None:
    """``prediction.csv`` of a result folder (per model and frame: estimated and true speed and
    yaw rate, their errors), checked; None when the folder has none."""
    return _read_table(Path(folder), PREDICTION_FILE, PREDICTION_COLUMNS, PREDICTION_COLUMNS[1:])


def _text(v) -> str:
    if v is None or (not isinstance(v, str) and pd.isna(v)):
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def frame_rows(folder: str | Path) -> tuple[list[str], dict[str, list[list[str]]]]:
    """The columns and, per frame (as text), each model's row of the current-frame table: the
    completeness columns and the prediction columns the folder's tables have, as display text."""
    folder = Path(folder)
    parts = []
    comp = _read_table(folder, "completeness.csv", ("model", "frame"), ("frame",))
    if comp is not None:
        parts.append(comp[["model", "frame", *[c for c in _COMPLETENESS_COLUMNS if c in comp.columns]]])
    pred = read_prediction(folder)
    if pred is not None:
        parts.append(pred[["model", "frame", *_PREDICTION_COLUMNS]])
    if not parts:
        return ["model"], {}
    merged = parts[0]
    for p in parts[1:]:
        merged = merged.merge(p, on=["model", "frame"], how="outer")
    merged = merged.sort_values("frame", kind="stable")
    columns = ["model", *[c for c in merged.columns if c not in ("model", "frame")]]
    rows: dict[str, list[list[str]]] = {}
    for rec in merged.itertuples(index=False):
        row = dict(zip(merged.columns, rec))
        rows.setdefault(str(int(row["frame"])), []).append([_text(row[c]) for c in columns])
    return columns, rows


def per_frame_plot_uri(df: pd.DataFrame) -> tuple[str, str]:
    """The small plot of a per-frame table (its numeric columns over frames) as a data URI and
    its caption; empty strings when there is nothing to draw."""
    from avo_xai.viz.per_frame_plot import MAX_PANELS, group_columns, per_frame_plot, plotted_columns

    fig = per_frame_plot(df)
    if fig is None:
        return "", ""
    columns = plotted_columns(df)
    shown = "" if len(columns) <= MAX_PANELS else f" (the first {MAX_PANELS} of its {len(columns)} numeric columns)"
    keys = [c for c in group_columns(df) if df[c].nunique(dropna=False) > 1]
    lines = f", a line for each {' and '.join(keys)}" if keys else ""
    return (png_data_uri(figure_to_png(fig, dpi=PLOT_DPI, tight=False)),
            f"the columns of the per-frame table below over frames{shown}{lines}")


def per_frame_table(df: pd.DataFrame, file_name: str, viewer: bool = True) -> Table:
    """A per-frame table under a small plot of its columns over frames, folded (a closed
    ``<details>``: a long table of numbers does not push the rest of the report away), with its
    frames linked to the viewer (``viewer``: the report has one); past :data:`PER_FRAME_ROWS`
    rows, a link to its CSV file beside the report (which then stays small) under the plot."""
    plot, plot_caption = per_frame_plot_uri(df)
    if len(df) <= PER_FRAME_ROWS:
        t = linked_table(df, link_columns=("frame",) if viewer else ())
        links = ", a frame number selects it in the viewer" if viewer else ""
        return Table(html=t.html, caption="per frame", plot=plot, plot_caption=plot_caption, collapsed=True,
                     summary=f"the table per frame: {len(df)} rows of {file_name} (click to show{links})")
    shown = ", and each frame's rows show under its panel in the viewer" if viewer else ""
    return Table(html=f'<p>{len(df)} rows, too many to show here: they are in <a href="{quote(file_name)}">'
                      f"{html.escape(file_name)}</a> beside this report{shown}.</p>", caption="per frame",
                 plot=plot, plot_caption=plot_caption)


# -- the viewer -----------------------------------------------------------------------------------
def _jpeg_uri(path: Path) -> str:
    img = read_image(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ResultError(f"{path} is not a readable image; {_RERUN}")
    if img.shape[1] > EMBED_MAX_WIDTH:
        h = max(1, round(img.shape[0] * EMBED_MAX_WIDTH / img.shape[1]))
        img = cv2.resize(img, (EMBED_MAX_WIDTH, h), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ResultError(f"{path} could not be encoded as JPEG; {_RERUN}")
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _embedded(folder: Path, index: FrameIndex, budget: float, progress: bool) -> dict[str, list[str]] | None:
    """Every map's panels as JPEG data URIs, or None as soon as they exceed ``budget`` bytes."""
    out: dict[str, list[str]] = {name: [] for name in index.maps}
    total = 0
    jobs = [(name, t) for name in index.maps for t in index.frames]
    with tqdm(jobs, desc="report: embed panels", unit="panel", disable=not progress, leave=False) as bar:
        for name, t in bar:
            uri = _jpeg_uri(index.panel(folder, name, t))
            total += len(uri)
            if total > budget:
                return None
            out[name].append(uri)
    return out


def _relative(folder: Path, index: FrameIndex, report_dir: Path) -> dict[str, list[str]]:
    """Every map's panels as URLs relative to the report's folder."""
    base = os.path.relpath(folder.resolve(), report_dir.resolve())
    out = {}
    for name in index.maps:
        srcs = []
        for t in index.frames:
            rel = PurePosixPath(*Path(base).parts, *PurePosixPath(index.maps[name].format(frame=t)).parts)
            srcs.append(quote(rel.as_posix()))  # ':' and spaces escaped: never read as a URL scheme
        out[name] = srcs
    return out


def embedded_size(folder: str | Path) -> int:
    """The bytes the folder's panels take embedded in a report (base64 JPEG, every map), to compare
    with :data:`EMBED_BUDGET`."""
    folder = Path(folder)
    index = read_frame_index(folder)
    return sum(len(_jpeg_uri(index.panel(folder, name, t))) for name in index.maps for t in index.frames)


def viewer_section(folder: str | Path, embed: bool | None = None, report_dir: str | Path | None = None,
                   budget: float | None = None, progress: bool = True, viewer_id: str = "frame-viewer",
                   rows: tuple[list[str], dict[str, list[list[str]]]] | None = None) -> Section:
    """A report section that browses every frame's panel of a saliency result folder.

    ``embed``: True embeds every panel as a JPEG data URI (the report stands alone), False
    references the PNG files by paths relative to ``report_dir`` (default: the folder, where the
    report goes), None embeds when the panels fit ``budget`` bytes (default :data:`EMBED_BUDGET`)
    and references them otherwise. The current frame's rows of ``completeness.csv`` and
    ``prediction.csv`` show under the panel, or ``rows`` (columns, frame -> rows as text) of the
    analysis's own. A damaged folder raises :class:`ResultError`."""
    folder = Path(folder)
    index = read_frame_index(folder)
    budget = EMBED_BUDGET if budget is None else budget
    srcs = None
    if embed is None or embed:
        srcs = _embedded(folder, index, math.inf if embed else budget, progress)
    embedded = srcs is not None
    if srcs is None:
        srcs = _relative(folder, index, Path(report_dir) if report_dir is not None else folder)
    columns, rows = rows if rows is not None else frame_rows(folder)
    order = sorted(index.maps, key=lambda n: (n != index.default_map, n == "signed"))
    data = {"frames": list(index.frames), "default_map": index.default_map, "map_order": order,
            "maps": {n: {"label": MAP_LABELS.get(n, n), "srcs": srcs[n]} for n in index.maps},
            "embedded": embedded, "columns": columns, "rows": rows}
    models = ", ".join(index.models)
    where = ("embedded in this file" if embedded else
             "the PNG files beside this report (keep the result folder together; each loads when shown)")
    text = [f"Every frame's panel ({len(index.frames)} frames{', ' + models if models else ''}, left to right "
            "after the frame itself): drag the slider, use the buttons or the left and right arrow keys; the "
            f"frame numbers in the tables below select their frame. Panels: {where}."]
    if len(order) > 1:
        text.append("The map buttons switch between the magnitude map (red: |attribution|) and the signed map "
                    "(red: evidence for more of the target, blue: for less), on one colour scale each.")
    return Section("Frame by frame", text=text, viewer=Viewer(id=viewer_id, data=data,
                                                              caption="the table: this frame's row of each model"))


# -- prediction -----------------------------------------------------------------------------------
def _attribution_stat(folder: Path) -> tuple[pd.DataFrame, str] | None:
    """The per-frame attribution statistic drawn under the errors: the moving-object share where
    the folder has it, else the covered share of the completeness table."""
    mv = _read_table(folder, "moving_share.csv", ("model", "frame", "moving_share"), ("frame", "moving_share"))
    if mv is not None and mv["moving_share"].notna().any():
        return mv[["model", "frame", "moving_share"]], "moving_share"
    comp = _read_table(folder, "completeness.csv", ("model", "frame"), ("frame",))
    if comp is not None and "covered_share" in comp.columns and pd.api.types.is_numeric_dtype(comp["covered_share"]):
        return comp[["model", "frame", "covered_share"]], "covered_share"
    return None


def prediction_sections(folder: str | Path, compact: bool = False, viewer: bool = True) -> list[Section]:
    """The prediction section of a result with ``prediction.csv``: the error timeline beside an
    attribution statistic, a summary per model (with the frame of the largest speed error
    linked to the viewer where the report has one: ``viewer`` and not ``compact``) and, unless
    ``compact``, the per-frame table; none without the table."""
    from avo_xai.evaluation.prediction import prediction_summary
    from avo_xai.viz.prediction_plot import error_timeline

    folder = Path(folder)
    pred = read_prediction(folder)
    if pred is None or pred.empty:
        return []
    has_gt = bool(pred["gt_speed_m"].notna().any())
    summary = prediction_summary(pred)
    worst = []
    for model in summary["model"]:
        err = pred.loc[pred["model"] == model, "speed_error_m"].abs()
        worst.append(pred.loc[err.idxmax(), "frame"] if err.notna().any() else None)
    summary["frame_of_max_abs_speed_error"] = worst
    stat = _attribution_stat(folder)
    fig = error_timeline(pred, *(stat if stat else (None, None)))
    caption = "speed estimate against the ground truth, speed and yaw-rate errors per frame" + (
        f", and the {stat[1].replace('_', ' ')} of the maps" if stat else "")
    text = ["What the models estimate on these frames: speed (translation a frame) and yaw rate against the "
            "ground truth, errors as estimate minus truth. The maps explain the estimated poses, wrong ones "
            "included." if has_gt else
            "The models' speed (translation a frame) and yaw rate estimates on these frames; the sequence has no "
            "ground truth, so the errors are n/a."]
    # an assembled (compact) report has no viewer for the frame links to select
    links = viewer and not compact
    tables = [linked_table(summary, "per model", link_columns=("frame_of_max_abs_speed_error",) if links else ())]
    if not compact:
        tables.append(per_frame_table(pred, PREDICTION_FILE, viewer=links))
    return [Section("Prediction", text=text, tables=tables,
                    figures=[Figure(png_data_uri(figure_to_png(fig)), caption)])]


__all__ = ["ANIMATION_BUDGET", "EMBED_BUDGET", "EMBED_MAX_WIDTH", "FRAMES_FILE", "JPEG_QUALITY", "PER_FRAME_ROWS",
           "PLOT_DPI", "FrameIndex", "embedded_size", "frame_rows", "per_frame_plot_uri", "per_frame_table",
           "prediction_sections", "read_frame_index", "read_prediction", "viewer_section"]
