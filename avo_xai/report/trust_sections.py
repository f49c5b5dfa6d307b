"""Report sections of a trust result folder (``avo-xai trust``), rebuilt from its files alone,
and the summary a saliency report shows when its folder holds a ``trust/`` result."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from avo_xai.errors import ResultError
from avo_xai.report.html import Figure, Section, png_data_uri, table

FIGURES = {
    "sanity": "Cascading randomisation: rank correlation and SSIM of |A| with the trained model's maps, as "
              "the layers are re-initialised from the head down to conv1 (Adebayo et al. 2018).",
    "faithfulness": "Deletion and insertion curves, mean over frames, normalised from F(x) (1) to F(baseline) "
                    "(0): most relevant patches first (morf), least first (lerf) and random; plain replacement "
                    "solid, ROAD (noisy linear imputation) dashed.",
    "memory": "Per frame, the share of F(x) - F(baseline) that comes from the current pair and from the "
              "recurrent state (joint IG over both, against the state baseline).",
}


def _figures(folder: Path, names=FIGURES) -> list[Figure]:
    return [Figure(png_data_uri((folder / f"{n}.png").read_bytes()), caption)
            for n, caption in names.items() if (folder / f"{n}.png").is_file()]


def trust_figures(folder: Path) -> list[tuple[str, object]]:
    """(name, matplotlib figure) of a trust folder, rebuilt from its tables: the randomisation
    cascade (trust.csv), the mean deletion / insertion curves (faithfulness_curves.csv) and the
    memory timeline (memory.csv)."""
    import numpy as np

    from avo_xai.trust.faithfulness import FaithfulnessCurves
    from avo_xai.viz.faithfulness_plot import faithfulness_figure
    from avo_xai.viz.memory_plot import memory_timeline
    from avo_xai.viz.sanity_plot import sanity_figure

    out = []
    trust = pd.read_csv(folder / "trust.csv")
    cascade = trust[trust["check"] == "cascading_randomisation"]
    cascade = cascade[cascade["metric"].isin(["spearman", "ssim"])]
    if len(cascade):
        out.append(("sanity", sanity_figure(cascade, title="Cascading randomisation (head to conv1)")))
    if (folder / "faithfulness_curves.csv").is_file():
        c = pd.read_csv(folder / "faithfulness_curves.csv")
        curves = {}
        for (model, method), g in c.groupby(["model", "method"], sort=False):
            means = g.groupby(["kind", "order", "replacement", "count"], sort=True).agg(
                fraction=("fraction", "mean"), normalised=("normalised", "mean")).reset_index()
            first = means.groupby(["kind", "order", "replacement"], sort=False)
            counts = np.sort(means["count"].unique())
            fractions = means.drop_duplicates("count").sort_values("count")["fraction"].to_numpy()
            table = {k: gg.set_index("count")["normalised"].reindex(counts).to_numpy() for k, gg in first}
            curves[f"{model} / {method}"] = FaithfulnessCurves(
                frame=-1, fractions=fractions, counts=counts, curves=table, f_input=1.0, f_baseline=0.0,
                n_patches=int(counts.max()))
        if curves:
            out.append(("faithfulness", faithfulness_figure(curves, normalised=True,
                                                            title="Deletion and insertion, mean over frames")))
    if (folder / "memory.csv").is_file():
        out.append(("memory", memory_timeline(pd.read_csv(folder / "memory.csv"),
                                              title="Share of F(x) - F(baseline) from the pair and from memory")))
    return out


def trust_summary(trust: pd.DataFrame) -> pd.DataFrame:
    """One row per model and method: the headline figures of ``trust.csv``."""
    def pick(g, check, metric, stage=None):
        v = g[(g["check"] == check) & (g["metric"] == metric)]
        if stage is not None:
            v = v[v["stage"].fillna("") == stage]
        return float(v["value"].iloc[-1]) if len(v) else float("nan")

    rows = []
    for (model, method), g in trust.groupby(["model", "method"], sort=False):
        rows.append({"model": model, "method": method,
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
    out = pd.DataFrame(rows)
    return out.dropna(axis=1, how="all")


def trust_sections(folder: Path, m: dict, compact: bool, csv, difference_sentence, intervals_note: str) -> list[Section]:
    """The sections of a trust folder; ``csv`` and ``difference_sentence`` are the checked
    readers of :mod:`avo_xai.report.sections` (passed in to keep one reading of tables)."""
    p = m.get("parameters", {})
    trust = csv(folder, "trust.csv")
    missing = {"model", "method", "check", "metric", "stage", "value"} - set(trust.columns)
    if missing:
        raise ResultError(f"{folder / 'trust.csv'} lacks the columns {', '.join(sorted(missing))}; rerun avo-xai trust")
    summary = trust_summary(trust)
    out = [Section(f"Trust: sequence {p.get('seq')}, frames {p.get('frames')}", text=[
        f"Target {p.get('target')}, {p.get('baseline')} baseline, {p.get('steps')} IG steps. Covered share: "
        "(F(x) - F(baseline)) / F(x), the part of the output any attribution can explain. Rank corr. conv1: "
        "Spearman correlation of |A| with the trained model's maps once every layer is re-initialised (low is "
        "good; a flagged method's maps barely change). Deletion AUC: the mean normalised output as patches are "
        "replaced most relevant first; lower than random means the ranking finds what the output depends on. "
        "With plain replacement, insertion most relevant first passes through the same images as deletion "
        "least relevant first, so those two areas agree; ROAD breaks that symmetry.",
        intervals_note], tables=[table(summary, index=False)])]
    flagged = summary[summary.get("flagged", pd.Series(dtype=float)) == 1.0] if "flagged" in summary else summary[:0]
    if len(flagged):
        out[0].notes.append("Maps that barely change when the model is randomised (rank correlation above 0.5 "
                            "at conv1), so they follow the image rather than the model: "
                            + ", ".join(f"{r['model']} / {r['method']}" for _, r in flagged.iterrows()))
    mem = csv(folder, "memory_summary.csv", required=False)
    if mem is not None:
        sentences = [difference_sentence(r) for _, r in csv(folder, "memory_differences.csv", required=False)
                     .iterrows()] if (folder / "memory_differences.csv").is_file() else []
        out.append(Section("Memory: the pair against the recurrent state", text=[
            "Integrated gradients over the pair and the recurrent state together, so that F(x) - F(baseline) "
            f"splits into what the current pair and what memory contributed (state baseline "
            f"{p.get('trust_memory_state_baseline', 'zero')}).", *sentences],
            tables=[table(mem, index=False)], figures=_figures(folder, {"memory": FIGURES["memory"]})))
    vs_random = csv(folder, "faithfulness_vs_random.csv", required=False)
    if vs_random is not None:
        text = []
        for _, r in vs_random.iterrows():
            row = r.copy()
            row["model_a"], row["model_b"] = f"{r['model']} / {r['method']} {r['kind']} ({r['replacement']}) morf", "random"
            row["statistic"] = float("nan")
            text.append(difference_sentence(row))
        diffs = csv(folder, "faithfulness_differences.csv", required=False)
        if diffs is not None and len(diffs):
            plain = diffs[(diffs["order"] == "morf") & (diffs["replacement"] == "plain")]
            for _, r in plain.iterrows():
                row = r.copy()
                row["model_a"] = f"{r['method']} {r['kind']} morf AUC, {r['model_a']}"
                row["statistic"] = float("nan")
                text.append(difference_sentence(row))
        out.append(Section("Faithfulness: deletion and insertion", text=[
            "Patches of both frames ranked by the attribution (signed sum where the method's signs carry "
            "meaning) are replaced by the baseline (plain) or by noisy linear imputation from their "
            "neighbours (ROAD, which keeps the replaced region from looking like a new object).", *text],
            figures=_figures(folder, {"faithfulness": FIGURES["faithfulness"]})))
    if (folder / "sanity.png").is_file():
        out.append(Section("Sanity: cascading randomisation", figures=_figures(folder, {"sanity": FIGURES["sanity"]})))
    return out


def linked_trust(folder: Path) -> list[Section]:
    """A saliency folder's ``trust/`` result, summarised and linked; nothing where it has none."""
    sub = folder / "trust"
    if not (sub / "trust.csv").is_file():
        return []
    summary = trust_summary(pd.read_csv(sub / "trust.csv"))
    return [Section("Trust checks", text=["How far these maps can be trusted; the full report has the "
                                          "intervals and the per-frame tables."],
                    links=[("the trust report (trust/report.html)", "trust/report.html")],
                    tables=[table(summary, index=False)], figures=_figures(sub))]
