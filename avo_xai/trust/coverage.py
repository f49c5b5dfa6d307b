"""Coverage: how much of the output the attribution explains at all, (F(x) - F(baseline)) / F(x),
and how exactly it does (completeness, for methods with that property)."""

from __future__ import annotations

import pandas as pd

from avo_xai.trust.base import CheckOutput, TrustCheck, TrustContext, register_check, rows


class CoverageCheck(TrustCheck):
    name, title, files = "coverage", "Coverage", ("coverage.csv",)

    def run(self, ctx: TrustContext) -> CheckOutput:
        tables, parts = [], []
        for method, result in ctx.attributions.items():
            t = result.completeness_table()
            tables.append(t)
            parts.append(rows(ctx.name, method, "coverage", "covered_share", "", float(t["covered_share"].mean())))
            if t["completeness"].notna().any():
                parts.append(rows(ctx.name, method, "coverage", "completeness_median", "",
                                  float(t["completeness"].median())))
        out = CheckOutput(tables={"coverage.csv": pd.concat(tables, ignore_index=True)} if tables else {})
        if parts:
            out.rows = pd.concat(parts, ignore_index=True)
        return out


COVERAGE = register_check(CoverageCheck())
