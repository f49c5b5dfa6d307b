"""Reading a result folder for a report: its manifest, its tables checked against what its kind
declares, its JSON files and images, and the sections every kind shares (provenance, moving
objects, model differences). Reports are rebuilt from folders alone, never from live objects."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import pandas as pd

from avo_xai._opencv import read_image
from avo_xai.errors import ResultError
from avo_xai.report.html import Figure, Section, figure_to_png, key_values, png_data_uri, table
from avo_xai.results import MANIFEST, ResultKind, kind_named, read_manifest
from avo_xai.stats.bootstrap import MIN_INTERVAL_FRAMES, TOO_FEW_FRAMES, row_note

RERUN = "rerun the command that wrote the folder"

# what a damaged folder can still raise past the checks (a value of the wrong type, a category
# without a colour): reported as one line naming the folder instead of a traceback
DAMAGE = (KeyError, IndexError, TypeError, ValueError, AttributeError, cv2.error)

#: what the intervals of every report are (one sentence, for any section that shows them)
INTERVALS_NOTE = ("Intervals are circular block-bootstrap intervals over frames (blocks of consecutive frames, "
                  "since neighbouring frames are correlated; the estimate plus or minus a t quantile for the "
                  "number of blocks times the bootstrap standard error); a difference is the first model minus "
                  "the second, both resampled on the same frames. On fewer than "
                  f"{MIN_INTERVAL_FRAMES} frames there is none ({TOO_FEW_FRAMES}): it would not hold its 95 %.")

#: tables several kinds write, with the columns the shared sections read
SHARED_TABLES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "moving_share_summary.csv": (("model", "mean_share", "mean_area", "share_to_area_ratio"),
                                 ("mean_share", "mean_area", "share_to_area_ratio")),
    "moving_share_differences.csv": (("model_a", "model_b", "difference", "ci_low", "ci_high"),
                                     ("difference", "ci_low", "ci_high")),
}


@dataclass(frozen=True)
class Layout:
    """How a folder's sections go into a page: ``compact`` leaves out animations, viewers and
    per-frame tables; ``report_dir`` is where the page goes (panels that are not embedded are
    linked relative to it; default: the folder); ``viewer_id`` tells the page's viewers apart."""

    compact: bool = False
    report_dir: Path | None = None
    viewer_id: str = "frame-viewer"


def damaged(folder: Path, err: Exception) -> ResultError:
    return ResultError(f"{folder} is a damaged result ({type(err).__name__}: {err}); {RERUN}")


class ResultFolder:
    """A result folder and its kind, read for a report."""

    def __init__(self, path: str | Path, manifest: dict | None = None, kind: ResultKind | None = None) -> None:
        self.path = Path(path)
        self.manifest = manifest if manifest is not None else read_manifest(self.path)
        self.kind = kind or kind_named(self.manifest.get("kind"), self.path)

    def __truediv__(self, name: str) -> Path:
        return self.path / name

    def __fspath__(self) -> str:
        return str(self.path)

    def __str__(self) -> str:
        return str(self.path)

    def png_uri(self, path: Path, width: int | None = None) -> str:
        """A PNG of the folder as a data URI, shrunk to ``width`` pixels (a print-resolution
        sheet in a page)."""
        img = read_image(path)
        if img is None:
            raise ResultError(f"{path} is not a readable image; {RERUN}")
        if width is not None and img.shape[1] > width:
            img = cv2.resize(img, (width, round(img.shape[0] * width / img.shape[1])), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".png", img)
        return png_data_uri(buf.tobytes())

    def csv(self, name: str, required: bool = True, **read_kwargs) -> pd.DataFrame | None:
        """A table of the folder, checked: a missing required table, one that does not parse
        and one without the columns its kind declares raise :class:`ResultError` naming it."""
        p = self.path / name
        if not p.is_file():
            if required:
                raise ResultError(f"{p} is missing, so {self.path} is an incomplete result; {RERUN}")
            return None
        try:
            df = pd.read_csv(p, **read_kwargs)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ResultError(f"{p} is not a readable CSV table ({first}); {RERUN}") from None
        # a row whose every value is NaN (not even its model or frame) holds nothing to show: left
        # out, so that a table of nothing but such rows reads as empty (report --from warns of it)
        df = df.dropna(how="all").reset_index(drop=True) if len(df) else df
        columns, numeric = {**SHARED_TABLES, **self.kind.tables}.get(name, ((), ()))
        missing = [c for c in columns if c not in df.columns]
        if missing:
            raise ResultError(f"{p} lacks the column{'s' if len(missing) > 1 else ''} {', '.join(missing)}; {RERUN}")
        for c in numeric:  # an empty table (one model: no differences) has nothing to check
            if len(df) and not pd.api.types.is_numeric_dtype(df[c]):
                raise ResultError(f"{p} has non-numbers in column {c}; {RERUN}")
        return df

    def json(self, name: str, kind: type):
        p = self.path / name
        if not p.is_file():
            raise ResultError(f"{p} is missing, so {self.path} is an incomplete result; {RERUN}")
        try:
            value = json.loads(p.read_text())
        except (UnicodeDecodeError, ValueError, RecursionError) as err:
            raise ResultError(f"{p} is not valid JSON ({err}); {RERUN}") from None
        if not isinstance(value, kind):
            raise ResultError(f"{p} holds a JSON {type(value).__name__}, not a {kind.__name__}; {RERUN}")
        return value

    def parameters(self, *keys: str) -> dict:
        """The manifest's parameters, with the keys a section needs."""
        p = self.manifest.get("parameters")
        missing = list(keys) if not isinstance(p, dict) else [k for k in keys if k not in p]
        if missing:
            raise ResultError(f"{self.path / MANIFEST} lacks the parameter{'s' if len(missing) > 1 else ''} "
                              f"{', '.join(missing)}; {RERUN}")
        return p

    def image(self, path: Path):
        img = read_image(path)
        if img is None:
            raise ResultError(f"{path} is not a readable image; {RERUN}")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def banners(self) -> list[str]:
        """The manifest's banners (a model used outside its training data), checked."""
        banners = self.manifest.get("banners", [])
        if not isinstance(banners, list) or not all(isinstance(b, str) for b in banners):
            raise ResultError(f"{self.path / MANIFEST} has a 'banners' entry that is not a list of sentences; {RERUN}")
        return banners

    def figures(self) -> list[tuple[str, object]]:
        """(name, matplotlib figure) pairs of the folder (its kind's figures)."""
        if self.kind.figures is None:
            return []
        try:
            return self.kind.figures(self)
        except DAMAGE as err:
            raise damaged(self.path, err) from None

    def figure_sections(self) -> list[Figure]:
        return [Figure(png_data_uri(figure_to_png(fig)), name.replace("_", " ")) for name, fig in self.figures()]

    def sections(self, layout: Layout | None = None) -> list[Section]:
        try:
            return self.kind.sections(self, layout or Layout())
        except DAMAGE as err:
            raise damaged(self.path, err) from None

    # -- sections several kinds share ---------------------------------------------------------------
    def provenance(self) -> Section:
        m = self.manifest
        ck = {f"{n} checkpoint": f"{c.get('path')} (sha256 {c.get('sha256')})" for n, c in m.get("checkpoints", {}).items()}
        data = {f"data {k}": v for k, v in m.get("data", {}).items()}
        versions = ", ".join(f"{k} {v}" for k, v in m.get("versions", {}).items())
        return Section("Parameters and provenance", tables=[
            key_values(m.get("parameters", {}), "parameters"),
            key_values(ck | data | {"command": m.get("command"), "created": m.get("created"),
                                    "versions": versions}, "provenance")])

    def differences(self, name: str, named: bool = True) -> list[str]:
        """The sentences of a differences table (none when the folder has no such table)."""
        df = self.csv(name, required=False)
        if df is None:
            return []
        if not named:
            df = df.drop(columns="statistic", errors="ignore")
        return [difference_sentence(r) for _, r in df.iterrows()]

    def interval_text(self, name: str) -> list[str]:
        """What the intervals are and one sentence per model difference."""
        diffs = self.differences(name)
        return [INTERVALS_NOTE + " Differences between models:", *diffs] if diffs else []

    def moving(self, origin: str) -> list[Section]:
        mv = self.csv("moving_share_summary.csv", required=False)
        if mv is None:
            return []
        diffs = self.differences("moving_share_differences.csv", named=False)
        ci = [INTERVALS_NOTE + " ci_low and ci_high bound the ratio."] if "ci_low" in mv.columns else []
        return [Section("Moving-object share", text=[
            f"Share of attribution mass on moving-object pixels ({origin}) against the share of the image they "
            "cover, over frames with moving objects in view; a ratio below 1 means the model looks at moving "
            "objects less than their area would suggest.", *ci,
            *(["Difference of the ratio between models:"] + diffs if diffs else [])], tables=[table(mv, index=False)])]


def _num(v: float) -> str:
    return "n/a" if pd.isna(v) else f"{v:.3g}"


def difference_sentence(row) -> str:
    """``avo - deepvo: -0.12 [95 % CI -0.3, 0.05]: no significant difference`` for one row of a
    differences table (with ``statistic, `` in front when the row names one); ``avo - deepvo:
    -0.12 (too few frames for an interval)`` and no verdict where the row has no interval."""
    level = row.get("level", 0.95)
    level = 0.95 if pd.isna(level) else float(level)
    lo, hi = row["ci_low"], row["ci_high"]
    head = f"{row['statistic']}, " if "statistic" in row and not pd.isna(row["statistic"]) else ""
    if pd.isna(lo) or pd.isna(hi):  # no interval, so no verdict either way
        return f"{head}{row['model_a']} - {row['model_b']}: {_num(row['difference'])} ({row_note(row)})"
    verdict = "significant" if lo > 0 or hi < 0 else "no significant difference"
    return (f"{head}{row['model_a']} - {row['model_b']}: {_num(row['difference'])} "
            f"[{100 * level:g} % CI {_num(lo)}, {_num(hi)}]: {verdict}")
