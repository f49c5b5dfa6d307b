"""Accuracy per gradient evaluation: GL-50, the nested rule and the model's fitted placement
side by side against float64 IG, every frame, with the evaluations each spends (the error
estimate and the refinement of ``--tolerance`` included).

    python benchmarks/ig_accuracy.py [--models avo,deepvo] [--json FILE] [--quick] [--ladder]

For every model and frame (real KITTI 06 frames 20:26 and 40:46 from ../shared/data/kitti_mini,
built-in 07 frames 100:110; ``--quick``: two frames of each), the reference is float64 IG of 400
Gauss-Legendre points on a float64 copy of the model (the explained function of the engine: the
pair with the recurrent state of the sequence held, target trans_norm, black baseline). Against
it, relative L2 over both frames' maps of, in float32 through the engine's own path:

- ``gl50``: captum's Gauss-Legendre with 50 points (the default without a tolerance);
- ``nested``: ``--tolerance 0.01 --rule nested`` (levels 4, 12, 36, 108, ...);
- ``fitted``: ``--tolerance 0.01 --rule fitted``, the placement fitted once per model on
  built-in 07 frames :data:`FIT_FRAMES` (none of them measured here), whose cost is reported
  once per model, as RiemannOpt's fit of its points is;

each with the evaluations it spent, its true error and (for the tolerances) its own estimate.
``--ladder``: also, on every other frame, the fewest evaluations of each captum rule and the
nested rule that reach 1 % and 0.5 % (costly; the earlier results hold them).

Also called from ``benchmarks/ig_bench.py --accuracy``. Prints a table and writes JSON (default
benchmarks/results/ig_accuracy.json; none with --quick unless --json is given). Accuracy and
evaluation counts do not depend on the machine's load; the seconds do.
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
TOLERANCE = 0.01
#: the built-in 07 frames each model's placement is fitted on (evenly spaced over 20:260)
FIT_FRAMES = (60, 140, 220)
#: the target of item 1 of issue 37: evaluations a frame (mean), median and max true error
GOAL = {"mean_evaluations": 36.0, "median_true_error": 0.01, "max_true_error": 0.015}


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

    def tolerance_run(self, tol: float, rule: str = "nested", placement=None) -> dict:
        """The engine with ``--tolerance tol --rule rule`` (``placement``: the fitted rule's)."""
        from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer

        eng = SequenceExplainer(self.engine.model, self.engine.ckpt,
                                AttributionSettings(target="trans_norm", baseline="black", steps=4, tolerance=tol,
                                                    rule=rule), name=self.engine.name)
        if placement is not None:
            eng.use_placement(placement)
        t0 = time.perf_counter()
        fa = eng.attribute_frame(self.prev, self.cur, self.state, self.t)
        got = np.concatenate([fa.prev, fa.cur]).astype(np.float64)
        return {"evaluations": fa.gradient_evaluations, "points": fa.steps, "estimate": fa.quadrature_error,
                "true_error": float(np.linalg.norm(got - self.exact) / np.linalg.norm(self.exact)),
                "seconds": round(time.perf_counter() - t0, 2)}

    def fixed_run(self, rule: str, n: int) -> dict:
        t0 = time.perf_counter()
        err = self.error(rule, n)
        return {"evaluations": n, "points": n, "estimate": float("nan"), "true_error": err,
                "seconds": round(time.perf_counter() - t0, 2)}


def fit_model_placement(spec: str, model, ckpt) -> tuple[object, dict]:
    """The model's placement fitted on built-in 07 :data:`FIT_FRAMES`, and what the fit cost."""
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
    from avo_xai.data.builtin import ensure_builtin
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack

    seq = KittiOdometry(str(ensure_builtin(["07"], progress=False))).sequence("07")
    stack = FrameStack.load(seq, range(0, max(FIT_FRAMES) + 1), tuple(model.input_size), progress=False)
    eng = SequenceExplainer(model, ckpt, AttributionSettings(target="trans_norm", baseline="black", tolerance=TOLERANCE,
                                                             rule="fitted"), name=spec)
    t0 = time.perf_counter()
    placement = eng.fit_placement(stack, list(FIT_FRAMES))
    info = {"frames": list(FIT_FRAMES), "data": "built-in 07", "evaluations": eng._fit_charge,
            "seconds": round(time.perf_counter() - t0, 1), "placement": placement.to_json()}
    return placement, info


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
    ap.add_argument("--ladder", action="store_true", help="also the fewest evaluations of each rule to 1 %% and 0.5 %%")
    ap.add_argument("--json", default=None)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context
    from avo_xai.models.registry import load_model
    from avo_xai.results import machine_info

    t_start, load_before = time.perf_counter(), os.getloadavg()
    rows, frame_rows, fits = [], [], {}
    for spec in args.models.split(","):
        model, ckpt = load_model(spec)
        placement, fits[spec] = fit_model_placement(spec, model, ckpt)
        print(f"{spec}: placement fitted on built-in 07 frames {list(FIT_FRAMES)} ({fits[spec]['evaluations']} "
              f"evaluations, once): error constant {placement.error_constant:g}, estimate factor "
              f"{placement.estimate_factor:g}", flush=True)
        for label, root, seq_id, frames in frame_sets(args.quick):
            seq = KittiOdometry(root).sequence(seq_id)
            stack = FrameStack.load(seq, range(0, max(frames) + 1), tuple(model.input_size), progress=False)
            context = run_context(model, stack)
            for k, t in enumerate(frames):
                frame = Frame(spec, model, ckpt, stack, context, t)
                runs = {"gl50": frame.fixed_run("gausslegendre", 50),
                        "nested": frame.tolerance_run(TOLERANCE, "nested"),
                        "fitted": frame.tolerance_run(TOLERANCE, "fitted", placement)}
                frame_rows.append({"model": spec, "data": label, "frame": t, **runs})
                print(f"{spec} {label} {t}: " + "; ".join(
                    f"{name} {r['evaluations']} evaluations, true error {100 * r['true_error']:.2f} %"
                    + ("" if not np.isfinite(r["estimate"]) else f" (estimated {100 * r['estimate']:.2f} %)")
                    for name, r in runs.items()), flush=True)
                if not args.ladder or k % 2:
                    continue
                for rule in RULES:
                    found = evaluations_to(frame, rule)
                    rows.append({"model": spec, "data": label, "frame": t, "rule": rule,
                                 "to_1pct": found[0.01], "to_0.5pct": found[0.005]})
                    print(f"    {rule:18s} to 1 %: {found[0.01]}, to 0.5 %: {found[0.005]}", flush=True)
    summary = summarise(rows, frame_rows)
    print_summary(summary)
    out = args.json or (None if args.quick else str(REPO / "benchmarks" / "results" / "ig_accuracy.json"))
    if out:
        Path(out).write_text(json.dumps({
            "command": "python benchmarks/ig_accuracy.py " + " ".join(argv or sys.argv[1:]),
            "machine": machine_info(), "load_average_before": [round(v, 2) for v in load_before],
            "load_average_after": [round(v, 2) for v in os.getloadavg()],
            "seconds": round(time.perf_counter() - t_start, 1),
            "reference": f"float64 Gauss-Legendre, {REFERENCE_POINTS} points", "tolerance": TOLERANCE,
            "goal": GOAL, "fits": fits, "summary": summary, "frames": frame_rows, "ladder": rows}, indent=1))
        print(f"wrote {out}")
    return 0


def _median(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def summarise(rows, frame_rows) -> dict:
    out = {"ladder": {}, "rules": {}}
    for model in dict.fromkeys(r["model"] for r in rows + frame_rows):
        for rule in RULES:
            sel = [r for r in rows if r["model"] == model and r["rule"] == rule]
            if sel:
                out["ladder"].setdefault(model, {})[rule] = {
                    "median_to_1pct": _median([r["to_1pct"] for r in sel]),
                    "median_to_0.5pct": _median([r["to_0.5pct"] for r in sel]),
                    "frames_not_reached_1pct": sum(r["to_1pct"] is None for r in sel), "frames": len(sel)}
        t = [r for r in frame_rows if r["model"] == model]
        for name in ("gl50", "nested", "fitted"):
            runs = [r[name] for r in t]
            if not runs:
                continue
            ratio = [r["estimate"] / r["true_error"] for r in runs if r["true_error"] > 0 and np.isfinite(r["estimate"])]
            found = {"mean_evaluations": float(np.mean([r["evaluations"] for r in runs])),
                     "median_true_error": float(np.median([r["true_error"] for r in runs])),
                     "max_true_error": float(np.max([r["true_error"] for r in runs])),
                     "estimate_over_true": [float(np.min(ratio)), float(np.max(ratio))] if ratio else None,
                     "seconds_per_frame": float(np.mean([r["seconds"] for r in runs])), "frames": len(runs)}
            found["meets_goal"] = bool(found["mean_evaluations"] <= GOAL["mean_evaluations"]
                                       and found["median_true_error"] <= GOAL["median_true_error"]
                                       and found["max_true_error"] <= GOAL["max_true_error"])
            out["rules"].setdefault(model, {})[name] = found
    return out


def print_summary(summary: dict) -> None:
    if summary["ladder"]:
        print("\nevaluations to 1 % / 0.5 % of float64 IG (median over frames)")
        for model, rules in summary["ladder"].items():
            for rule, r in rules.items():
                miss = f" (1 % not reached on {r['frames_not_reached_1pct']} of {r['frames']})" \
                    if r["frames_not_reached_1pct"] else ""
                print(f"  {model:8s} {rule:18s} {r['median_to_1pct']} / {r['median_to_0.5pct']}{miss}")
    print(f"\nagainst float64 IG ({REFERENCE_POINTS} Gauss-Legendre points), every frame; tolerance {TOLERANCE:g}")
    print(f"  {'model':8s} {'rule':8s} {'evaluations':>11s} {'median':>8s} {'max':>8s}  estimate / true   goal")
    for model, rules in summary["rules"].items():
        for name, r in rules.items():
            ratio = "" if not r["estimate_over_true"] else f"{r['estimate_over_true'][0]:.2f}-{r['estimate_over_true'][1]:.2f}"
            print(f"  {model:8s} {name:8s} {r['mean_evaluations']:11.1f} {100 * r['median_true_error']:7.2f}% "
                  f"{100 * r['max_true_error']:7.2f}%  {ratio:16s} {'met' if r['meets_goal'] else 'not met'}")


if __name__ == "__main__":
    sys.exit(main())
