"""The report of a trust result folder, rebuilt from its files: the headline table, every
interval the checks found in one table with its forest plot, then each check's own sections;
and the summary a saliency report shows when its folder holds a ``trust/`` result."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from avo_xai.errors import ResultError
from avo_xai.report.folder import INTERVALS_NOTE
from avo_xai.report.html import Figure, Section, png_data_uri, table
from avo_xai.stats.bootstrap import TOO_FEW_FRAMES, row_note
from avo_xai.trust.base import TRUST_COLUMNS, registered_checks

INTERVALS_FILE = "intervals.csv"
INTERVAL_COLUMNS = ["check", "statistic", "model", "estimate", "ci_low", "ci_high", "kind"]
#: written after INTERVAL_COLUMNS (a folder from before it has none): why a row has no bounds
NOTE_COLUMN = "note"


def figure_of(folder, name: str, caption: str) -> list[Figure]:
    """The folder's ``name.png`` as an embedded figure, or none."""
    path = Path(folder) / f"{name}.png"
    return [Figure(png_data_uri(path.read_bytes()), caption)] if path.is_file() else []


def interval_rows(check: str, summary: pd.DataFrame | None = None, differences: pd.DataFrame | None = None,
                  model: str = "model") -> pd.DataFrame:
    """Rows of ``intervals.csv`` from a :func:`~avo_xai.stats.bootstrap.model_intervals` table
    and a :func:`~avo_xai.stats.bootstrap.frame_differences` one: INTERVAL_COLUMNS and the
    note (empty, or why the bounds are NaN: too few frames for an interval)."""
    def notes(df: pd.DataFrame) -> list[str]:
        return [row_note(r) for _, r in df.iterrows()]

    parts = []
    if summary is not None and len(summary):
        parts.append(pd.DataFrame({"check": check, "statistic": summary["statistic"], "model": summary[model],
                                   "estimate": summary["estimate"], "ci_low": summary["ci_low"],
                                   "ci_high": summary["ci_high"], "kind": "interval", NOTE_COLUMN: notes(summary)}))
    if differences is not None and len(differences):
        parts.append(pd.DataFrame({"check": check, "statistic": differences["statistic"],
                                   "model": differences["model_a"] + " - " + differences["model_b"],
                                   "estimate": differences["difference"], "ci_low": differences["ci_low"],
                                   "ci_high": differences["ci_high"], "kind": "difference",
                                   NOTE_COLUMN: notes(differences)}))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=[*INTERVAL_COLUMNS, NOTE_COLUMN])


def trust_summary(trust: pd.DataFrame) -> pd.DataFrame:
    """One row per model and method: the headline figures of ``trust.csv``."""
    def pick(g, check, metric, stage=None):
        v = g[(g["check"] == check) & (g["metric"] == metric)]
        if stage is not None:
            v = v[v["stage"].fillna("") == stage]
        return float(v["value"].iloc[-1]) if len(v) else float("nan")

    out = []
    for (model, method), g in trust.groupby(["model", "method"], sort=False):
        if method == "-":  # checks of the model rather than of a method's maps
            continue
        out.append({"model": model, "method": method,
                    "covered share": pick(g, "coverage", "covered_share"),
                    "rank corr. conv1": pick(g, "cascading_randomisation", "spearman", "conv1"),
                    "flagged": pick(g, "cascading_randomisation", "flagged"),
                    "deletion AUC morf": pick(g, "deletion", "auc_morf", "plain"),
                    "random": pick(g, "deletion", "auc_random", "plain"),
                    "lerf": pick(g, "deletion", "auc_lerf", "plain"),
                    "insertion AUC morf": pick(g, "insertion", "auc_morf", "plain"),
                    "ROAD deletion morf": pick(g, "deletion", "auc_morf", "road"),
                    "ROAD random": pick(g, "deletion", "auc_random", "road"),
                    "infidelity": pick(g, "infidelity", "infidelity")})
    return pd.DataFrame(out).dropna(axis=1, how="all")


def trust_figures(folder) -> list[tuple[str, object]]:
    """(name, matplotlib figure) of a trust folder: the forest plot of its intervals and each
    check's figures, rebuilt from the tables."""
    from avo_xai.viz.forest_plot import forest_plot

    out = []
    path = Path(folder) / INTERVALS_FILE
    if path.is_file():
        iv = pd.read_csv(path)
        if len(iv):
            out.append(("intervals", forest_plot(iv, title="Every interval of the trust checks (95 %)")))
    for check in registered_checks():
        out += check.figures(folder)
    return out


def trust_sections(folder, compact: bool = False) -> list[Section]:
    """The sections of a trust folder, its tables read and checked by ``folder``."""
    p = folder.manifest.get("parameters", {})
    trust = folder.csv("trust.csv")
    missing = set(TRUST_COLUMNS) - set(trust.columns)
    if missing:
        raise ResultError(f"{folder / 'trust.csv'} lacks the columns {', '.join(sorted(missing))}; rerun avo-xai trust")
    summary = trust_summary(trust)
    head = Section(f"Trust: sequence {p.get('seq')}, frames {p.get('frames')}", text=[
        f"Target {p.get('target')}, {p.get('baseline')} baseline, {p.get('steps')} IG steps. Covered share: "
        "(F(x) - F(baseline)) / F(x), the part of the output any attribution can explain. Rank corr. conv1: "
        "Spearman correlation of |A| with the trained model's maps once every layer is re-initialised (low is "
        "good; a flagged method's maps barely change). Deletion AUC: the mean normalised output as patches are "
        "replaced most relevant first; lower than random means the ranking finds what the output depends on. "
        "With plain replacement, insertion most relevant first passes through the same images as deletion "
        "least relevant first, so those two areas agree; ROAD breaks that symmetry.", INTERVALS_NOTE],
        tables=[table(summary, index=False)] if len(summary) else [],
        banners=[b for b in folder.manifest.get("banners", []) if isinstance(b, str)])
    flagged = summary[summary["flagged"] == 1.0] if "flagged" in summary else summary[:0]
    if len(flagged):
        head.notes.append("Maps that barely change when the model is randomised (rank correlation above 0.5 at "
                          "conv1), so they follow the image rather than the model: "
                          + ", ".join(f"{r['model']} / {r['method']}" for _, r in flagged.iterrows()))
    out = [head]
    iv = folder.csv(INTERVALS_FILE, required=False)
    if iv is not None and len(iv):
        out.append(Section("Intervals", text=[
            "Every statistic of the checks below with its block-bootstrap interval, and every paired difference "
            "between models (first minus second; an interval that holds 0 is no significant difference). A row "
            f"without bounds has {TOO_FEW_FRAMES} (its note says so), and no verdict either way."],
            tables=[table(iv, index=False)],
            figures=figure_of(folder, "intervals", "the intervals of the table, one row each")))
    for check in registered_checks():
        out += check.sections(folder)
    return out


def linked_trust(folder) -> list[Section]:
    """A saliency folder's ``trust/`` result, summarised and linked; nothing where it has none."""
    sub = Path(folder) / "trust"
    if not (sub / "trust.csv").is_file():
        return []
    summary = trust_summary(pd.read_csv(sub / "trust.csv"))
    figs = [f for name in ("intervals", "sanity", "faithfulness", "memory", "input_dependence")
            for f in figure_of(sub, name, name.replace("_", " "))]
    return [Section("Trust checks", text=["How far these maps can be trusted; the full report has the "
                                          "intervals and the per-frame tables."],
                    links=[("the trust report (trust/report.html)", "trust/report.html")],
                    tables=[table(summary, index=False)], figures=figs)]
