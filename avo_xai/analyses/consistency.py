"""Salient-category consistency (the paper's consistency analysis, made quantitative): per model,
frame and semantic category the attribution mass, its share of the frame's total, the category's
area share and their ratio (density); the top salient category per frame and how stable it is."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from avo_xai.stats.bootstrap import FrameStatistic, entropy_bits, frame_differences, mean, model_intervals
from avo_xai.attribution.result import AttributionResult
from avo_xai.errors import ResultError
from avo_xai.report.folder import RERUN, Layout, ResultFolder
from avo_xai.report.html import Section, table
from avo_xai.report.writer import ResultWriter
from avo_xai.results import ResultKind, register_kind
from avo_xai.viz.plots import timeline_figure

COLUMNS = ["model", "frame", "category", "mass", "share", "area_share", "density"]


@dataclass
class ConsistencyResult:
    seq: str
    table: pd.DataFrame  # COLUMNS
    label_colors: dict[str, tuple[int, int, int]]
    origin: str = ""
    notes: list[str] = field(default_factory=list)

    def top(self) -> pd.DataFrame:
        """The top salient category (largest share) of every (model, frame)."""
        idx = self.table.groupby(["model", "frame"], sort=False)["share"].idxmax()
        return self.table.loc[idx, ["model", "frame", "category", "share"]].reset_index(drop=True)

    def frame_table(self) -> pd.DataFrame:
        """Per (model, frame), frames in order: the top category, ``switch`` (1 where it differs
        from the model's previous frame, NaN on its first frame) and one 0/1 column
        ``top_<category>`` per category any model has on top: the rows the intervals resample."""
        top = self.top()
        order = list(dict.fromkeys(top["model"]))
        top = top.sort_values("frame", kind="stable")
        cats = list(dict.fromkeys(top["category"]))
        parts = []
        for model in order:
            g = top[top["model"] == model].reset_index(drop=True)
            c = g["category"].to_numpy()
            switch = np.r_[np.nan, (c[1:] != c[:-1]).astype(float)] if len(c) else np.array([])
            ind = {f"top_{k}": (c == k).astype(float) for k in cats}
            parts.append(pd.DataFrame({"model": model, "frame": g["frame"].to_numpy(), "category": c,
                                       "switch": switch, **ind}))
        cols = ["model", "frame", "category", "switch", *(f"top_{k}" for k in cats)]
        return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)

    def _statistics(self, frames: pd.DataFrame) -> dict[str, FrameStatistic]:
        cols = tuple(c for c in frames.columns if c.startswith("top_"))
        return {"switch_rate": FrameStatistic(("switch",), mean), "entropy_bits": FrameStatistic(cols, entropy_bits)}

    def summary(self, **bootstrap) -> pd.DataFrame:
        """Per model: top-category switches, the dominant category and its share of frames,
        entropy (bits) of the top-category distribution; ``ci_low``/``ci_high`` (switch rate) and
        ``entropy_ci_low``/``entropy_ci_high`` are block-bootstrap intervals over frames
        (``bootstrap``: arguments of :func:`~avo_xai.stats.bootstrap.block_bootstrap`), NaN with
        ``note`` / ``entropy_note`` saying "too few frames for an interval" on fewer frames than
        :data:`~avo_xai.stats.bootstrap.MIN_INTERVAL_FRAMES`. The plug-in entropy of a resample
        is biased low."""
        frames = self.frame_table()
        ci = model_intervals(frames, self._statistics(frames), **bootstrap).set_index(["model", "statistic"])
        rows = []
        for model, g in self.top().groupby("model", sort=False):
            cats = g.sort_values("frame")["category"].to_numpy()
            counts = pd.Series(cats).value_counts()
            p = counts.to_numpy() / len(cats)
            rows.append({"model": model, "frames": len(cats),
                         "switches": int((cats[1:] != cats[:-1]).sum()),
                         "switch_rate": float((cats[1:] != cats[:-1]).mean()) if len(cats) > 1 else 0.0,
                         "ci_low": ci.loc[(model, "switch_rate"), "ci_low"],
                         "ci_high": ci.loc[(model, "switch_rate"), "ci_high"],
                         "dominant": counts.index[0], "dominant_share": float(p[0]),
                         "entropy_bits": float(-(p * np.log2(p)).sum()) + 0.0,  # + 0.0: no -0 for one category
                         "entropy_ci_low": ci.loc[(model, "entropy_bits"), "ci_low"],
                         "entropy_ci_high": ci.loc[(model, "entropy_bits"), "ci_high"],
                         "note": ci.loc[(model, "switch_rate"), "note"],
                         "entropy_note": ci.loc[(model, "entropy_bits"), "note"]})
        return pd.DataFrame(rows)

    def differences(self, **bootstrap) -> pd.DataFrame:
        """Paired differences (model_a minus model_b, the same frame blocks for both) of switch
        rate and entropy between every pair of models; the columns of
        :data:`~avo_xai.stats.bootstrap.DIFFERENCE_COLUMNS`."""
        frames = self.frame_table()
        return frame_differences(frames, self._statistics(frames), **bootstrap)

    def _repr_html_(self) -> str:
        return f"<b>ConsistencyResult</b> sequence {self.seq}" + self.summary().to_html(
            index=False, float_format=lambda v: f"{v:.3g}")


def category_table(result: AttributionResult, labels_of) -> pd.DataFrame:
    """Rows of COLUMNS for one model; ``labels_of(frame, size)`` gives the label mask (values
    of ``label_set``) at the attribution size. Both frames of the pair count, each with its own
    mask, so shares of a (model, frame) sum to 1."""
    size = tuple(result.input_size)
    rows = []
    for fa in result.frames:
        parts = ((np.abs(fa.prev).sum(0), labels_of(fa.frame - 1, size)),
                 (np.abs(fa.cur).sum(0), labels_of(fa.frame, size)))
        total = sum(m.sum() for m, _ in parts)
        n_pix = sum(lab.size for _, lab in parts)
        values = np.unique(np.concatenate([lab.ravel() for _, lab in parts]))
        for v in values:
            mass = float(sum(m[lab == v].sum() for m, lab in parts))
            area = float(sum((lab == v).sum() for _, lab in parts)) / n_pix
            share = mass / total if total > 0 else 0.0
            rows.append({"model": result.model, "frame": fa.frame, "category": int(v), "mass": mass,
                         "share": share, "area_share": area, "density": share / area if area > 0 else np.nan})
    return pd.DataFrame(rows, columns=COLUMNS)


def run_consistency(results: dict[str, AttributionResult], segmentation, seq: str) -> ConsistencyResult:
    """Category masses of every model's attributions over the masks of ``segmentation``."""
    segmentation.require(sorted({t for r in results.values() for fa in r.frames for t in (fa.frame - 1, fa.frame)}))
    tables = [category_table(r, segmentation.labels) for r in results.values()]
    table = pd.concat(tables, ignore_index=True)
    ls = segmentation.label_set
    table["category"] = [ls.name_of(int(v)) for v in table["category"]]
    # one row per (model, frame, category name): label sets may map several values to one name
    table = table.groupby(["model", "frame", "category"], sort=False, as_index=False).agg(
        mass=("mass", "sum"), share=("share", "sum"), area_share=("area_share", "sum"))
    table["density"] = table["share"] / table["area_share"].where(table["area_share"] > 0)
    colors = {name: tuple(int(c) for c in ls.color_of(name)) for name in table["category"].unique()}
    return ConsistencyResult(seq=seq, table=table[COLUMNS], label_colors=colors, origin=segmentation.origin,
                             notes=list(segmentation.notes))


# -- the result folder ------------------------------------------------------------------------------
def report_figures(folder: ResultFolder) -> list[tuple[str, object]]:
    """The top-category timeline of every model, drawn from top.csv and categories.json."""
    seq = folder.parameters("seq")["seq"]
    top = folder.csv("top.csv")
    colors = {k: tuple(v) for k, v in folder.json("categories.json", dict).items()}
    unknown = sorted(set(top["category"].astype(str)) - set(colors))
    if unknown:
        raise ResultError(f"{folder / 'top.csv'} names categories that {folder / 'categories.json'} has no "
                          f"colour for ({', '.join(unknown[:5])}); {RERUN}")
    return [("timeline", timeline_figure(top, colors, title=f"top salient category, sequence {seq}"))]


def report_sections(folder: ResultFolder, layout: Layout) -> list[Section]:
    """The report sections of a consistency result folder, from its files alone."""
    compact = layout.compact
    from avo_xai.report.frame_viewer import prediction_sections

    p = folder.parameters("seq", "frames")
    return [
        Section(f"Salient-category consistency: sequence {p['seq']}, frames {p['frames']}", banners=folder.banners(),
                text=[
            f"For each frame the category with the largest share of attribution mass ({folder.manifest.get('origin', '')}); "
            "switches count changes of the top category between consecutive frames, entropy is that of the "
            "top-category distribution (bits).", *folder.interval_text("differences.csv")],
            notes=folder.manifest.get("notes", []),
            figures=folder.figure_sections(), tables=[table(folder.csv("summary.csv"), "summary per model",
                                                            index=False)]),
        *prediction_sections(folder, compact, viewer=False),  # a consistency report has no frame viewer
        *folder.moving(folder.manifest.get("moving_origin", "")),
        Section("Mean share, area share and density per category", tables=[table(folder.csv("category_means.csv"),
                                                                                  index=False)]),
        folder.provenance(),
    ]


_DIFFERENCES = (("model_a", "model_b", "statistic", "difference", "ci_low", "ci_high"), ("difference", "ci_low", "ci_high"))
KIND = register_kind(ResultKind(
    name="consistency", sections=report_sections, figures=report_figures,
    tables={"top.csv": (("model", "frame", "category"), ("frame",)), "summary.csv": (("model",), ()),
            "category_means.csv": (("model", "category"), ()), "differences.csv": _DIFFERENCES},
    title=lambda m: f"Consistency: sequence {m['parameters']['seq']}"))


def write_consistency(result: ConsistencyResult, run, out, source, segmentation) -> Path:
    """consistency.csv, top.csv, summary.csv, differences.csv, category means, moving share (summary and
    differences), timeline, report."""
    from avo_xai.analyses.moving import moving_differences, moving_share, moving_summary
    from avo_xai.analyses.saliency import prediction, prediction_extras

    params = {"seq": result.seq, "frames": f"{run.frames.start}:{run.frames.stop}", **run.settings.to_dict()}
    with ResultWriter(KIND, out, params, checkpoints=run.checkpoints, subtitle=source.label,
                      data={"source": source.label, "root": str(source.root), "masks": result.origin}) as w:
        w.table("consistency.csv", result.table)
        w.table("top.csv", result.top())
        w.table("summary.csv", result.summary())
        w.table("differences.csv", result.differences())
        means = result.table.groupby(["model", "category"], sort=False)[["share", "area_share", "density"]].mean()
        w.table("category_means.csv", means.reset_index().sort_values(["model", "share"], ascending=[True, False]))
        w.json("categories.json", {k: list(v) for k, v in result.label_colors.items()}, indent=None)
        per_frame = pd.concat([moving_share(r, segmentation.moving) for r in run.results.values()], ignore_index=True)
        w.table("moving_share.csv", per_frame)
        w.table("moving_share_summary.csv", moving_summary(per_frame))
        w.table("moving_share_differences.csv", moving_differences(per_frame))
        w.extra(origin=result.origin, moving_origin=segmentation.moving_origin, notes=result.notes,
                cache_hits=run.cache_hits, computed_frames=run.computed, models=run.models, runner=run.runner,
                wall_seconds=round(run.wall_seconds, 2), context=run.contexts, shards=run.shards)
        w.extra(**prediction_extras(run, w.folder, prediction(run)))  # prediction.csv and the banners
    return Path(out)
