"""Faithfulness of every method's maps: deletion and insertion curves of every frame (plain
replacement; ROAD on every ``road_every``-th frame), infidelity on every ``infidelity_every``-th,
and block-bootstrap intervals of the curve areas against random orders and between models. The
curves are :mod:`avo_xai.trust.curves`, ROAD's imputation :mod:`avo_xai.trust.road`, the
perturbation metrics :mod:`avo_xai.trust.perturbation`."""

from __future__ import annotations

import time
from contextlib import contextmanager

import numpy as np
import pandas as pd
import torch

from avo_xai._progress import tqdm
from avo_xai.report.html import Section
from avo_xai.stats.bootstrap import auc_differences
from avo_xai.trust.base import CheckOutput, TrustCheck, TrustContext, register_check, rows
from avo_xai.trust.curves import FaithfulnessCurves, faithfulness_of_maps
from avo_xai.trust.perturbation import infidelity
from avo_xai.trust.report import figure_of

CAPTION = ("Deletion and insertion curves, mean over frames, normalised from F(x) (1) to F(baseline) (0): most "
           "relevant patches first (morf), least first (lerf) and random; plain replacement solid, ROAD (noisy "
           "linear imputation) dashed.")


#: perturbed pairs a forward call: the small models' forward costs the same per pair from 16 up,
#: and a frame's curves are a few hundred pairs
PAIRS_PER_CALL = 32


class _RoadProgress:
    """What the bar says while ROAD runs: its imputation is the costly part of the check, so
    the postfix names it, the frame of the ROAD frames it is at and the pairs imputed so far."""

    def __init__(self, bar, n_frames: int) -> None:
        self.bar, self.n_frames, self.done, self.seconds = bar, n_frames, 0, 0.0
        self._t0 = 0.0

    @contextmanager
    def frame(self, road: bool):
        if not road:
            yield
            return
        self._t0 = time.perf_counter()
        self.bar.set_postfix_str(f"ROAD imputation, frame {self.done + 1}/{self.n_frames}")
        try:
            yield
        finally:
            self.done += 1
            self.seconds += time.perf_counter() - self._t0
            self.bar.set_postfix_str(f"ROAD {self.done}/{self.n_frames} frames, {self.seconds:.0f} s")

    def pairs(self, done: int, total: int) -> None:
        if done % 16 == 0 or done == total:
            self.bar.set_postfix_str(f"ROAD imputation, frame {self.done + 1}/{self.n_frames}: "
                                     f"{done}/{total} pairs")


class FaithfulnessCheck(TrustCheck):
    name, title = "faithfulness", "Faithfulness: deletion and insertion"
    files = ("faithfulness_auc.csv", "faithfulness_curves.csv", "infidelity.csv", "faithfulness_means.csv",
             "faithfulness_vs_random.csv", "faithfulness_differences.csv")

    def enabled(self, trust) -> bool:
        return bool(trust.faithfulness)

    def run(self, ctx: TrustContext) -> CheckOutput:
        trust = ctx.trust
        # frame by frame, every method at once: the random orders, the distinct plain pairs and
        # ROAD's masks of a frame are shared by its methods (faithfulness_of_maps)
        by_frame: dict[int, list] = {}
        for method, result in ctx.attributions.items():
            for k, fa in enumerate(result.frames):
                by_frame.setdefault(fa.frame, []).append((method, k, fa))
        road_frames = [t for t, entries in by_frame.items() if any(k % trust.road_every == 0 for _, k, _ in entries)]
        aucs = {method: [] for method in ctx.attributions}
        curves = {method: [] for method in ctx.attributions}
        scores = {method: [] for method in ctx.attributions}
        bar = tqdm(total=len(by_frame), desc=f"faithfulness {ctx.name}", unit="frame", disable=not ctx.progress,
                   leave=False)
        road = _RoadProgress(bar, len(road_frames))
        for t, entries in by_frame.items():
            forward = ctx.pair_forward(t)
            prev, cur = ctx.images(t)
            bp, bc = ctx.baselines(t)
            groups: dict[tuple, dict] = {}
            for method, k, fa in entries:
                replacements = ("plain", "road") if k % trust.road_every == 0 else ("plain",)
                by = "signed" if ctx.attributions[method].signed else "abs"
                groups.setdefault(replacements, {})[method] = (fa.prev, fa.cur, by)
            for replacements, maps in groups.items():
                with road.frame("road" in replacements):
                    found = faithfulness_of_maps(forward, prev[0].numpy(), cur[0].numpy(), bp[0].numpy(),
                                                 bc[0].numpy(), maps, frame=t, patch=trust.patch,
                                                 steps=trust.curve_steps, replacements=replacements,
                                                 n_random=trust.n_random, seed=trust.seed + t,
                                                 batch=getattr(forward, "pairs_per_call", PAIRS_PER_CALL),
                                                 on_imputation=road.pairs if ctx.progress else None)
                for method, c in found.items():
                    aucs[method].append(c.auc_table(model=ctx.name, method=method))
                    curves[method].append(c.curve_table(model=ctx.name, method=method))
            for method, k, fa in entries:
                if k % trust.infidelity_every == 0:
                    value = infidelity(forward, (prev, cur), (torch.from_numpy(fa.prev)[None],
                                                              torch.from_numpy(fa.cur)[None]), seed=trust.seed + t)
                    scores[method].append({"model": ctx.name, "method": method, "frame": t,
                                           "infidelity": float(value)})
            bar.update()
        bar.close()
        # method by method, as the tables have always been laid out
        aucs = [a for method in aucs for a in aucs[method]]
        curves = [c for method in curves for c in curves[method]]
        scores = [s for method in scores for s in scores[method]]
        if not aucs:
            return CheckOutput()
        auc = pd.concat(aucs, ignore_index=True)
        inf = pd.DataFrame(scores, columns=["model", "method", "frame", "infidelity"])
        parts = [rows(ctx.name, method, kind, f"auc_{order}", repl, float(v))
                 for (method, kind, order, repl), v in auc.groupby(["method", "kind", "order", "replacement"],
                                                                   sort=False)["auc"].mean().items()]
        parts += [rows(ctx.name, method, "infidelity", "infidelity", "", float(g["infidelity"].mean()))
                  for method, g in inf.groupby("method", sort=False)]
        return CheckOutput(rows=pd.concat(parts, ignore_index=True),
                           tables={"faithfulness_auc.csv": auc, "infidelity.csv": inf,
                                   "faithfulness_curves.csv": pd.concat(curves, ignore_index=True)})

    def combine(self, tables, trust) -> dict[str, pd.DataFrame]:
        auc = tables.get("faithfulness_auc.csv")
        if auc is None or not len(auc):
            return {}
        comparison = auc_differences(auc, seed=trust.seed)
        return {"faithfulness_means.csv": comparison.means, "faithfulness_vs_random.csv": comparison.orders,
                "faithfulness_differences.csv": comparison.models}

    def figures(self, folder) -> list[tuple[str, object]]:
        from avo_xai.viz.faithfulness_plot import faithfulness_figure

        c = folder.csv("faithfulness_curves.csv", required=False)
        if c is None:
            return []
        curves = {}
        for (model, method), g in c.groupby(["model", "method"], sort=False):
            means = g.groupby(["kind", "order", "replacement", "count"], sort=True).agg(
                fraction=("fraction", "mean"), normalised=("normalised", "mean")).reset_index()
            counts = np.sort(means["count"].unique())
            fractions = means.drop_duplicates("count").sort_values("count")["fraction"].to_numpy()
            table = {k: gg.set_index("count")["normalised"].reindex(counts).to_numpy()
                     for k, gg in means.groupby(["kind", "order", "replacement"], sort=False)}
            curves[f"{model} / {method}"] = FaithfulnessCurves(
                frame=-1, fractions=fractions, counts=counts, curves=table, f_input=1.0, f_baseline=0.0,
                n_patches=int(counts.max()))
        return [("faithfulness", faithfulness_figure(curves, normalised=True,
                                                     title="Deletion and insertion, mean over frames"))] if curves else []

    def sections(self, folder) -> list[Section]:
        from avo_xai.report.folder import difference_sentence

        vs_random = folder.csv("faithfulness_vs_random.csv", required=False)
        if vs_random is None:
            return []
        text = []
        for _, r in vs_random.iterrows():
            row = r.copy()
            row["model_a"], row["model_b"] = f"{r['model']} / {r['method']} {r['kind']} ({r['replacement']}) morf", "random"
            row["statistic"] = float("nan")
            text.append(difference_sentence(row))
        diffs = folder.csv("faithfulness_differences.csv", required=False)
        if diffs is not None and len(diffs):
            for _, r in diffs[(diffs["order"] == "morf") & (diffs["replacement"] == "plain")].iterrows():
                row = r.copy()
                row["model_a"] = f"{r['method']} {r['kind']} morf AUC, {r['model_a']}"
                row["statistic"] = float("nan")
                text.append(difference_sentence(row))
        return [Section(self.title, text=[
            "Patches of both frames ranked by the attribution (signed sum where the method's signs carry "
            "meaning) are replaced by the baseline (plain) or by noisy linear imputation from their "
            "neighbours (ROAD, which keeps the replaced region from looking like a new object).", *text],
            figures=figure_of(folder, "faithfulness", CAPTION))]


FAITHFULNESS = register_check(FaithfulnessCheck())
