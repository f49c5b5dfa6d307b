"""Memory: how much of a recurrent model's explained output came from its state, measured two
ways. Jointly: integrated gradients over the pair and the state together from a baseline pair
and a state baseline (:class:`~avo_xai.attribution.memory.MemoryAttribution`), whose parts sum
to F(x, s) - F(x_b, s_b). By intervention: the output change when the pair alone is replaced by
the baseline with the real state held, F(x, s) - F(x_b, s), and when the state alone is,
F(x, s) - F(x, s_b), each over the same total. The two differ where the parts interact: the
joint path credits the pair with what it does along the whole way from an empty memory, the
intervention with what it does beside the real memory."""

from __future__ import annotations

import pandas as pd

from avo_xai.attribution.memory import MemoryAttribution
from avo_xai.report.html import Section, table
from avo_xai.stats.bootstrap import FrameStatistic, frame_differences, mean, model_intervals
from avo_xai.trust.base import CheckOutput, TrustCheck, TrustContext, register_check, rows
from avo_xai.trust.report import figure_of, interval_rows

STATISTICS = {name: FrameStatistic((name,), mean) for name in
              ("pair_share", "memory_share", "pair_effect_share", "memory_effect_share")}


class MemoryCheck(TrustCheck):
    name, title = "memory", "Memory: the pair against the recurrent state"
    files = ("memory.csv", "memory_summary.csv", "memory_differences.csv")

    def enabled(self, trust) -> bool:
        return bool(trust.memory)

    def run(self, ctx: TrustContext) -> CheckOutput:
        s, trust = ctx.settings, ctx.trust
        mem = MemoryAttribution(ctx.model, ctx.card, target=s.target, steps=s.steps,
                                state_baseline=trust.memory_state_baseline, seed=s.seed, name=ctx.name,
                                baseline=s.baseline)
        result = mem.explain(ctx.stack, ctx.frames, context=ctx.context, T_star=ctx.T_star, progress=ctx.progress)
        t = result.table()
        parts = [rows(ctx.name, "ig", self.name, metric, trust.memory_state_baseline, float(t[metric].mean()))
                 for metric in STATISTICS]
        return CheckOutput(rows=pd.concat(parts, ignore_index=True), tables={"memory.csv": t})

    def combine(self, tables, trust) -> dict[str, pd.DataFrame]:
        mem = tables.get("memory.csv")
        if mem is None or not len(mem):
            return {}
        summary = model_intervals(mem, STATISTICS, seed=trust.seed)
        diffs = frame_differences(mem, STATISTICS, seed=trust.seed)
        return {"memory_summary.csv": summary, "memory_differences.csv": diffs,
                "intervals.csv": interval_rows(self.name, summary, diffs)}

    def figures(self, folder) -> list[tuple[str, object]]:
        from avo_xai.viz.memory_plot import memory_timeline

        mem = folder.csv("memory.csv", required=False)
        return [("memory", memory_timeline(mem, title="Share of F(x) - F(baseline) from the pair and from memory"))] \
            if mem is not None else []

    def sections(self, folder) -> list[Section]:
        summary = folder.csv("memory_summary.csv", required=False)
        if summary is None:
            return []
        p = folder.manifest.get("parameters", {})
        return [Section(self.title, text=[
            "Jointly (pair_share, memory_share): integrated gradients over the pair and the recurrent state "
            "together, so that F(x) - F(baseline) splits into what the current pair and what memory contributed "
            f"along one path from the baseline pair and the {p.get('trust_memory_state_baseline', 'zero')} state. "
            "By intervention (pair_effect_share, memory_effect_share): the change of the output when only the pair "
            "is replaced by the baseline with the real state held, and when only the state is, each over the same "
            "total. They differ where pair and memory interact: the joint path credits the pair with what it does "
            "from an empty memory all the way, the intervention with what it does beside the memory the model "
            "really has; the effects need not sum to 1.", *folder.differences("memory_differences.csv")],
            tables=[table(summary, index=False)],
            figures=figure_of(folder, "memory", "Per frame, the joint shares of the pair and of the recurrent "
                                                "state (IG over both, against the state baseline)."))]


MEMORY = register_check(MemoryCheck())
