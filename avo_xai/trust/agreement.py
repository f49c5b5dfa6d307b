"""Agreement with the interventions: does each method's mass on an object predict what removing
the object does to the explained output?

Every object of each pair (on the built-in world: every object but buildings, re-rendered away;
on real frames with masks: the vehicle and person components, inpainted) is removed alone, the
state of the original sequence held, and the change of the explained function is set beside each
method's mass on the object (:mod:`avo_xai.stats.agreement`). A method whose interval for
Spearman's rho holds 0 is flagged: its maps do not rank the objects by what they do.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import torch

from avo_xai.data.frames import resize_rgb
from avo_xai.stats.agreement import agreement_scores, object_masses
from avo_xai.trust.base import CheckOutput, TrustCheck, TrustContext, register_check, rows

OBJECT_FILE = "agreement_objects.csv"


def object_source(sequence, labels=None):
    """The objects of a sequence: re-rendered on a generated world, inpainted where ``labels`` is
    a segmentation source (``labels.__self__``, the trust run's masks), else None."""
    from avo_xai.data.objects import InpaintedObjects, RenderedObjects

    if (sequence.seq_dir / "synthetic.json").is_file():
        return RenderedObjects(sequence)
    segmentation = getattr(labels, "__self__", None)
    if segmentation is not None and hasattr(segmentation, "label_set"):
        return InpaintedObjects(sequence, segmentation)
    return None


def _tensor(rgb: np.ndarray, size, device) -> torch.Tensor:
    return torch.from_numpy(resize_rgb(rgb, size).transpose(2, 0, 1).copy()).float().div_(255.0)[None].to(device)


def _cover(mask: np.ndarray, size) -> np.ndarray:
    import cv2

    return cv2.resize(mask.astype(np.float32), (size[1], size[0]), interpolation=cv2.INTER_AREA)


class AgreementCheck(TrustCheck):
    name, title = "agreement", "Agreement with the interventions"
    files = (OBJECT_FILE, "agreement.csv", "agreement_differences.csv")

    def enabled(self, trust) -> bool:
        return int(getattr(trust, "agreement_objects", 5)) > 0

    def run(self, ctx: TrustContext) -> CheckOutput:
        source = object_source(ctx.stack.sequence, ctx.labels)
        if source is None:  # real frames without masks: nothing to remove (the CLI says so)
            return CheckOutput()
        size = tuple(ctx.model.input_size)
        per_frame = int(getattr(ctx.trust, "agreement_objects", 5))
        found = []
        for t in ctx.frames:
            f = ctx.function(t)
            base = f.value(_tensor(ctx.stack.sequence.load_rgb(t - 1), size, ctx.device),
                           _tensor(ctx.stack.sequence.load_rgb(t), size, ctx.device))
            for obj in source.objects(t)[:per_frame]:
                prev, cur = source.without(obj)
                effect = f.value(_tensor(prev, size, ctx.device), _tensor(cur, size, ctx.device)) - base
                cover = (_cover(obj.prev, size), _cover(obj.cur, size))
                for method, result in ctx.attributions.items():
                    fa = result.frame(t)
                    mass_abs, mass_signed = object_masses(fa.prev, fa.cur, *cover)
                    x0, x1, y0, y1 = obj.bounds()
                    found.append({"model": ctx.name, "method": method, "frame": t, "object_id": obj.object_id,
                                  "object_class": obj.object_class, "area": obj.area, "x_min": x0, "x_max": x1,
                                  "y_min": y0, "y_max": y1, "mass_abs": mass_abs, "mass_signed": mass_signed,
                                  "effect": effect})
        table = pd.DataFrame(found)
        if not len(table):
            return CheckOutput()
        scores, _ = agreement_scores(table, seed=ctx.trust.seed)
        parts = [rows(ctx.name, r.method, self.name, metric, "",
                      math.nan if getattr(r, metric) is None else float(getattr(r, metric)))
                 for r in scores.itertuples()
                 for metric in ("spearman", "spearman_lo", "spearman_hi", "top_share", "chance_share",
                                "sign_agreement", "n_objects", "flagged")]
        return CheckOutput(rows=pd.concat(parts, ignore_index=True), tables={OBJECT_FILE: table})

    def combine(self, tables, trust) -> dict[str, pd.DataFrame]:
        table = tables.get(OBJECT_FILE)
        if table is None or not len(table):
            return {}
        scores, diffs = agreement_scores(table, seed=trust.seed)
        return {"agreement.csv": scores, "agreement_differences.csv": diffs}

    def figures(self, folder) -> list[tuple[str, object]]:
        from avo_xai.viz.agreement_plot import agreement_forest

        scores = folder.csv("agreement.csv", required=False)
        if scores is None or not len(scores):
            return []
        diffs = folder.csv("agreement_differences.csv", required=False)
        if diffs is None:
            diffs = pd.DataFrame(columns=["model", "method_a", "method_b", "difference", "low", "high"])
        return [("agreement", agreement_forest(scores, diffs))]

    def sections(self, folder) -> list:
        from avo_xai.report.html import Figure, Section, table
        from avo_xai.stats.agreement import ranking

        scores = folder.csv("agreement.csv", required=False)
        if scores is None or not len(scores):
            return []
        flagged = scores[scores.flagged.astype(str).str.lower() == "true"]
        notes = [f"{r.model}, {r.method}: the interval of spearman holds 0, so its maps do not rank the objects by "
                 "what they do" for r in flagged.itertuples()]
        figure = folder / "agreement.png"
        return [Section(self.title, notes=notes, text=[
            "Each object of each pair removed alone (the original state held): spearman ranks each method's |mass| "
            "on the object against the |effect| of removing it on the explained output, over all objects, with a "
            "95 % block-bootstrap interval over frames; top_share is the share of frames whose top-mass object is "
            "the top-effect one (chance_share: one picked at random)."],
            tables=[table(ranking(scores), "methods per model, best agreement first", index=False)],
            figures=[Figure(folder.png_uri(figure), "spearman per model and method")] if figure.is_file() else [])]


AGREEMENT = register_check(AgreementCheck())
