"""Accuracy per gradient evaluation: how many forward+backward passes of the pair each rule
needs to get IG within 1 % and 0.5 % of a float64 reference, and what ``--tolerance 0.01`` spends.

    python benchmarks/ig_accuracy.py [--models avo,deepvo] [--json FILE] [--quick]

For every model and frame (real KITTI 06 frames 20:26 and 40:46 from ../shared/data/kitti_mini,
built-in 07 frames 100:110; ``--quick``: two frames of each), the reference is float64 IG of 400
Gauss-Legendre points on a float64 copy of the model (the explained function of the engine: the
pair with the recurrent state of the sequence held, target trans_norm, black baseline). Against
it, relative L2 over both frames' maps of:

- each captum rule (riemann left/right/middle/trapezoid, Gauss-Legendre) and the nested midpoint
  rule at a ladder of point counts, in float32 through the engine's own path: the fewest
  evaluations that reach 1 % and 0.5 % (on every other frame, the search being costly);
- the engine with ``--tolerance 0.01`` (the nested rule refined level by level): the evaluations
  it spent, its true error and its own estimate, on every frame.

Also called from ``benchmarks/ig_bench.py --accuracy``. Prints a table and writes JSON
(default benchmarks/results/ig_accuracy.json; none with --quick unless --json is given).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_KITTI = REPO.parent / "shared" / "data" / "kitti_mini"
RULES = ("riemann_left", "riemann_right", "riemann_middle", "riemann_trapezoid", "gausslegendre", "nested")
LADDER = (4, 8, 12, 16, 20, 24, 28, 32, 36, 40, 48, 56, 64, 80, 96, 108, 128, 160, 200, 256, 324)
TARGETS = (0.01, 0.005)
REFERENCE_POINTS = 400


def frame_sets(quick: bool) -> list[tuple[str, str, str, list[int]]]:
    """(label, root, sequence, frames) of the measured frames."""
    from avo_xai.data.builtin import ensure_builtin

    sets = []
    if SHARED_KITTI.is_dir():
        a, b = (list(range(20, 26)), list(range(40, 46))) if not quick else ([20, 23], [40, 43])
        sets += [("KITTI 06", str(SHARED_KITTI), "06", a), ("KITTI 06", str(SHARED_KITTI), "06", b)]
    else:
        print(f"note: {SHARED_KITTI} not found: the real KITTI frames are left out", file=sys.stderr)
    sets.append(("built-in 07", str(ensure_builtin(["07"], progress=False)), "07",
                 list(range(100, 110)) if not quick else [100, 105]))
    return sets


def rule_nodes(rule: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions and weights (summing to the integral) of an n-point rule."""
    if rule == "nested":
        from avo_xai.attribution.quadrature import NestedMidpoint

        a, w = NestedMidpoint().nodes(n)
        return a, w / n
    from captum.attr._utils.approximation_methods import approximation_parameters

    steps, alphas = approximation_parameters(rule)
    return np.asarray(alphas(n), np.float64), np.asarray(steps(n), np.float64)


class Frame:
    """One frame of one model: the engine, its inputs, the float64 reference."""

    def __init__(self, name, model, ckpt, stack, context, t):
        from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer

        self.t = t
        self.engine = SequenceExplainer(model, ckpt, AttributionSettings(target="trans_norm", baseline="black"), name=name)
        images = stack.images(t - 1, t + 1)
        self.prev, self.cur = images[:1], images[1:]
        self.state = context.state_before(t)
        self.reference_native = context.reference_before(t)
        self.bp, self.bc = self.engine._baselines(self.prev, self.cur, t)
        self.z = None
        if self.engine.fast:
            (pair, z_x), (base, z_b) = self.engine._stem(self.prev, self.cur), self.engine._stem(self.bp, self.bc)
            self.z = (z_x, z_b, pair, base)
        self.exact = self._float64(model)

    def _float64(self, model) -> np.ndarray:
        from avo_xai.attribution.explained import ExplainedFunction
        from avo_xai.attribution.targets import make_target

        m64 = copy.deepcopy(model).double()
        state = tuple(s.double() for s in self.state)
        ref = None if self.reference_native is None else self.reference_native.double()
        fn = ExplainedFunction(m64, make_target("trans_norm"), state=state, reference=ref)
        a, w = rule_nodes("gausslegendre", REFERENCE_POINTS)
        prev, cur, bp, bc = (v.double() for v in (self.prev, self.cur, self.bp, self.bc))
        total = [torch.zeros_like(prev), torch.zeros_like(cur)]
        for k in range(0, len(a), 8):
            al = torch.tensor(a[k:k + 8], dtype=torch.float64).view(-1, 1, 1, 1)
            p = (bp + al * (prev - bp)).requires_grad_(True)
            q = (bc + al * (cur - bc)).requires_grad_(True)
            g = torch.autograd.grad(fn(p, q).sum(), (p, q))
            wk = torch.tensor(w[k:k + 8], dtype=torch.float64).view(-1, 1, 1, 1)
            total = [tt + (wk * gg).sum(0, keepdim=True) for tt, gg in zip(total, g)]
        return torch.cat([(prev - bp) * total[0], (cur - bc) * total[1]], 1)[0].detach().numpy()

    def error(self, rule: str, n: int) -> float:
        """The true error of the engine's float32 IG by ``rule`` with n points."""
        a, w = rule_nodes(rule, n)
        eng = self.engine
        fn = None if eng.fast else eng.function(self.state, None, self.reference_native)
        total = eng._gradient_sum(self.prev, self.cur, self.bp, self.bc, fn, None, self.state, a, w * n,
                                  eng.auto_batch, self.z if eng.fast else None)
        attr = eng._pull_back(total, n, self.prev, self.cur, self.bp, self.bc, self.z).double().numpy()
        return float(np.linalg.norm(attr - self.exact) / np.linalg.norm(self.exact))

    def tolerance_run(self, tol: float) -> dict:
        from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer

        eng = SequenceExplainer(self.engine.model, self.engine.ckpt,
                                AttributionSettings(target="trans_norm", baseline="black", steps=4, tolerance=tol),
                                name=self.engine.name)
        fa = eng.attribute_frame(self.prev, self.cur, self.state, self.t)
        got = np.concatenate([fa.prev, fa.cur]).astype(np.float64)
        return {"evaluations": fa.gradient_evaluations, "estimate": fa.quadrature_error,
                "true_error": float(np.linalg.norm(got - self.exact) / np.linalg.norm(self.exact))}


def evaluations_to(frame: Frame, rule: str, targets=TARGETS) -> dict[float, int | None]:
    """The fewest points of the ladder at which the error is within each target (and stays
    within it at the next rung: a rule's error wiggles with n)."""
    found: dict[float, int | None] = {t: None for t in targets}
    errors = {}
    ladder = [n for n in LADDER if not (rule.startswith("riemann") and n < 2)]
    for k, n in enumerate(ladder):
        errors[n] = frame.error(rule, n)
        for t in targets:
            if found[t] is None and errors[n] <= t:
                found[t] = n
        if all(v is not None for v in found.values()):
            break
    return found


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="avo,deepvo")
    ap.add_argument("--quick", action="store_true", help="two frames of each set")
    ap.add_argument("--json", default=None)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context
    from avo_xai.models.registry import load_model

    t_start = time.perf_counter()
    rows, tol_rows = [], []
    for spec in args.models.split(","):
        model, ckpt = load_model(spec)
        for label, root, seq_id, frames in frame_sets(args.quick):
            seq = KittiOdometry(root).sequence(seq_id)
            stack = FrameStack.load(seq, range(0, max(frames) + 1), tuple(model.input_size), progress=False)
            context = run_context(model, stack)
            for k, t in enumerate(frames):
                frame = Frame(spec, model, ckpt, stack, context, t)
                run = frame.tolerance_run(0.01)
                tol_rows.append({"model": spec, "data": label, "frame": t, **run})
                print(f"{spec} {label} {t}: --tolerance 0.01 spent {run['evaluations']} evaluations, true error "
                      f"{100 * run['true_error']:.2f} %, estimated {100 * run['estimate']:.2f} %", flush=True)
                if k % 2:
                    continue
                for rule in RULES:
                    found = evaluations_to(frame, rule)
                    rows.append({"model": spec, "data": label, "frame": t, "rule": rule,
                                 "to_1pct": found[0.01], "to_0.5pct": found[0.005]})
                    print(f"    {rule:18s} to 1 %: {found[0.01]}, to 0.5 %: {found[0.005]}", flush=True)
    summary = summarise(rows, tol_rows)
    print_summary(summary)
    out = args.json or (None if args.quick else str(REPO / "benchmarks" / "results" / "ig_accuracy.json"))
    if out:
        Path(out).write_text(json.dumps({"command": "python benchmarks/ig_accuracy.py " + " ".join(argv or sys.argv[1:]),
                                         "cores": os.cpu_count(), "seconds": round(time.perf_counter() - t_start, 1),
                                         "reference": f"float64 Gauss-Legendre, {REFERENCE_POINTS} points",
                                         "summary": summary, "rules": rows, "tolerance_0.01": tol_rows}, indent=1))
        print(f"wrote {out}")
    return 0


def _median(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def summarise(rows, tol_rows) -> dict:
    out = {"rules": {}, "tolerance_0.01": {}}
    for model in dict.fromkeys(r["model"] for r in rows + tol_rows):
        for rule in RULES:
            sel = [r for r in rows if r["model"] == model and r["rule"] == rule]
            if sel:
                out["rules"].setdefault(model, {})[rule] = {
                    "median_to_1pct": _median([r["to_1pct"] for r in sel]),
                    "median_to_0.5pct": _median([r["to_0.5pct"] for r in sel]),
                    "frames_not_reached_1pct": sum(r["to_1pct"] is None for r in sel), "frames": len(sel)}
        t = [r for r in tol_rows if r["model"] == model]
        if t:
            ratio = [r["estimate"] / r["true_error"] for r in t if r["true_error"] > 0 and np.isfinite(r["estimate"])]
            out["tolerance_0.01"][model] = {
                "mean_evaluations": float(np.mean([r["evaluations"] for r in t])),
                "median_true_error": float(np.median([r["true_error"] for r in t])),
                "max_true_error": float(np.max([r["true_error"] for r in t])),
                "estimate_over_true": [float(np.min(ratio)), float(np.max(ratio))] if ratio else None,
                "frames": len(t)}
    return out


def print_summary(summary: dict) -> None:
    print("\nevaluations to 1 % / 0.5 % of float64 IG (median over frames)")
    for model, rules in summary["rules"].items():
        for rule, r in rules.items():
            miss = f" (1 % not reached on {r['frames_not_reached_1pct']} of {r['frames']})" \
                if r["frames_not_reached_1pct"] else ""
            print(f"  {model:8s} {rule:18s} {r['median_to_1pct']} / {r['median_to_0.5pct']}{miss}")
    print("--tolerance 0.01 (nested rule)")
    for model, r in summary["tolerance_0.01"].items():
        print(f"  {model:8s} {r['mean_evaluations']:.1f} evaluations a frame, true error median "
              f"{100 * r['median_true_error']:.2f} %, max {100 * r['max_true_error']:.2f} %, estimate / true "
              f"{r['estimate_over_true']}")


if __name__ == "__main__":
    sys.exit(main())
