"""The default ``avo-xai trust`` run, the previous commit's code against the current one, side by
side on the same machine, with a per-check breakdown and the difference of their ``trust.csv``.

    python benchmarks/trust_bench.py [--frames 100:150] [--quick] [--previous DIR] [--current DIR]
                                     [--old-frames A:B] [--repeats N] [--json PATH]
                                     [--paths-only | --no-paths] [--memory-frames A:B] [--lag-frames A:B]

Both run ``avo-xai trust --seq 07 --frames A:B --no-cache`` (built-in data, both shipped models,
the default methods ig, saliency and input_x_gradient and every other default) in a subprocess
each, importing ``avo_xai`` from ``--previous`` (default: ``git archive HEAD`` exported to a
temporary folder, read-only) and from ``--current`` (default: this checkout; pass a copy of it to
keep editing while the benchmark runs). ``--no-cache``: a warm attribution cache would skip the
integrated gradients of whichever run came second. The runs alternate (old, new, new, old, ...
with ``--repeats``), since this machine's speed drifts with the work beside it; each child times
every check's ``run`` (per model, summed), the rest of ``run_trust`` (frames, context and the
attributions of every method) and ``write_trust`` (intervals, figures, report).

It prints the seconds of each, their ratio and the largest absolute and relative difference of
the values of the two ``trust.csv`` (per check and metric in the JSON), and writes
``benchmarks/results/trust_bench.json``. Goal (issue 27): the default run on 50 frames, two
models and three methods in at most 5 minutes on two cores. ``--old-frames`` runs the previous
code on a shorter range where it is too slow to run on the whole one (the new code then runs on
both, so that the ratio compares like with like). ``--quick``: frames 100:106.

Before the whole runs, the memory and lag checks' attributions (issue 37) are timed on both their
paths side by side in this process, alternating, on the same frames and context: the generic
route through the raw network (``frozen=False``, the previous path) and the frozen step (BatchNorm
folded, channels_last, no weight gradients; the new default), with the largest difference of
their values (relative to the size of F). The memory check as the default trust run has it
(target trans_norm, black baseline, zero state baseline, 50 steps) on ``--memory-frames``
(default 100:110); the lag profile with ``--lags 8`` on ``--lag-frames`` (default 100:105; nine
pairs a frame). ``--paths-only``: only these; ``--no-paths``: only the whole runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GOAL_S = 300.0
QUICK_FRAMES = "100:106"


# -- the child: one trust run, timed ------------------------------------------------------------------

def child(out: str, timings: str, frames: str) -> None:
    """Run the trust command on the ``avo_xai`` first on the path, timing its parts."""
    import avo_xai
    import avo_xai.analyses.trust as analysis
    from avo_xai.cli.main import main
    from avo_xai.trust.base import registered_checks

    seconds: dict[str, float] = {}

    def timed(name, fn):
        def wrapped(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
        return wrapped

    for check in registered_checks():
        check.run = timed(check.name, check.run)
    analysis.run_trust = timed("run_trust", analysis.run_trust)
    analysis.write_trust = timed("write_trust", analysis.write_trust)
    t0 = time.perf_counter()
    rc = main(["trust", "--seq", "07", "--frames", frames, "--no-cache", "--out", out])
    total = time.perf_counter() - t0
    checks = {k: v for k, v in seconds.items() if k not in ("run_trust", "write_trust")}
    breakdown = {"attributions_and_context": seconds.get("run_trust", 0.0) - sum(checks.values()), **checks,
                 "write_trust": seconds.get("write_trust", 0.0)}
    Path(timings).write_text(json.dumps({"rc": rc, "seconds": total, "avo_xai": avo_xai.__file__,
                                         "breakdown": {k: round(v, 2) for k, v in breakdown.items()}}))


# -- the memory and lag checks on both paths ---------------------------------------------------------

def _frames(spec: str) -> range:
    a, b = map(int, spec.split(":"))
    return range(a, b)


def path_bench(memory_frames: str, lag_frames: str, lags: int = 8, repeats: int = 1) -> dict:
    """Seconds of the memory and lag attributions on the generic route (old) and the frozen step
    (new), alternating, per model; with the largest difference of what they compute."""
    import numpy as np

    from avo_xai.attribution.engine import AttributionSettings
    from avo_xai.attribution.memory import MemoryAttribution
    from avo_xai.data.builtin import ensure_builtin
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context
    from avo_xai.models.registry import load_model
    from avo_xai.trust.base import TrustContext, TrustSettings
    from avo_xai.trust.lags import attribute_lags

    mem_range, lag_range = _frames(memory_frames), _frames(lag_frames)
    settings, trust = AttributionSettings(), TrustSettings(lags=lags)  # the trust command's defaults
    seq = KittiOdometry(str(ensure_builtin(["07"], progress=False))).sequence("07")
    out = {}
    for spec in ("avo", "deepvo"):
        model, card = load_model(spec)
        stack = FrameStack.load(seq, range(0, max(mem_range.stop, lag_range.stop)), tuple(model.input_size),
                                progress=False)
        context = run_context(model, stack)
        ctx = TrustContext(name=spec, model=model, card=card, stack=stack, frames=lag_range, settings=settings,
                           trust=trust, context=context)
        seconds = {"memory": {"old": [], "new": []}, "lags": {"old": [], "new": []}}
        found: dict = {}
        for r in range(repeats):
            for label in (("old", "new") if r % 2 == 0 else ("new", "old")):
                frozen = label == "new"
                t0 = time.perf_counter()
                mem = MemoryAttribution(model, card, target=settings.target, steps=settings.steps,
                                        state_baseline=trust.memory_state_baseline, seed=settings.seed, name=spec,
                                        baseline=settings.baseline, frozen=frozen)
                found[("memory", label)] = mem.explain(stack, mem_range, context=context, progress=False).table()
                seconds["memory"][label].append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                found[("lags", label)] = [attribute_lags(ctx, t, lags, settings.steps, settings.internal_batch,
                                                         trust.memory_state_baseline, frozen=frozen)[:3]
                                          for t in lag_range]
                seconds["lags"][label].append(time.perf_counter() - t0)
                print(f"    {spec} {label} path: memory {seconds['memory'][label][-1]:.1f} s ({len(mem_range)} frames), "
                      f"lags {seconds['lags'][label][-1]:.1f} s ({len(lag_range)} frames)", flush=True)
        old_t, new_t = found[("memory", "old")], found[("memory", "new")]
        size = np.maximum(old_t[["f_input", "f_baseline"]].abs().max(axis=1).to_numpy(), 1e-12)
        cols = ["f_input", "f_baseline", "f_memoryless", "f_pairless", "pair_sum", "memory_sum"]
        mem_diff = float(np.max(np.abs(old_t[cols].to_numpy() - new_t[cols].to_numpy()) / size[:, None]))
        lag_diff = 0.0
        for (s_old, fx, fb), (s_new, _, _) in zip(found[("lags", "old")], found[("lags", "new")]):
            lag_diff = max(lag_diff, max(abs(s_old[k] - s_new[k]) for k in s_old) / max(abs(fx), abs(fb), 1e-12))
        out[spec] = {}
        for check, frames, diff in (("memory", mem_range, mem_diff), ("lags", lag_range, lag_diff)):
            old_s, new_s = min(seconds[check]["old"]), min(seconds[check]["new"])
            out[spec][check] = {"frames": f"{frames.start}:{frames.stop}", "old_s": round(old_s, 1),
                                "new_s": round(new_s, 1), "ratio": round(old_s / new_s, 2),
                                "old_runs_s": [round(v, 1) for v in seconds[check]["old"]],
                                "new_runs_s": [round(v, 1) for v in seconds[check]["new"]],
                                "max_difference_over_F": diff}
    return {"what": "memory check (MemoryAttribution, 50 steps, zero state) and lag profile (attribute_lags, "
                    f"--lags {lags}, 50 steps) of built-in 07, old path = generic route through the raw network "
                    "(frozen=False), new path = the frozen step; min over repeats, alternating",
            "lags": lags, "repeats": repeats, "models": out}


def print_paths(paths: dict) -> None:
    print("memory and lag checks, old path (raw network) against new path (frozen step), same process:")
    for spec, checks in paths["models"].items():
        for check, r in checks.items():
            print(f"  {spec:7s} {check:7s} frames {r['frames']:8s} old {r['old_s']:7.1f} s  new {r['new_s']:7.1f} s  "
                  f"{r['ratio']:.2f}x   max difference {r['max_difference_over_F']:.1e} of F")


# -- the parent ----------------------------------------------------------------------------------------

def export_head(into: Path) -> Path:
    """The committed code (HEAD) as files, without touching the checkout's git state."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", "HEAD"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def run_one(code: Path, frames: str, work: Path, label: str) -> dict:
    out, timings = work / f"{label}-out", work / f"{label}-timings.json"
    env = {**os.environ, "PYTHONPATH": str(code)}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(out), str(timings), frames],
                          env=env, cwd=work, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0 or not timings.is_file():
        sys.stderr.write(proc.stderr[-4000:])
        raise SystemExit(f"the {label} run failed (exit {proc.returncode})")
    found = json.loads(timings.read_text())
    if not Path(found["avo_xai"]).resolve().is_relative_to(code.resolve()):
        raise SystemExit(f"the {label} run imported {found['avo_xai']}, not the code in {code}")
    return {"wall_s": round(wall, 1), "seconds": round(found["seconds"], 1), "breakdown": found["breakdown"],
            "out": str(out)}


def csv_difference(old_dir: str, new_dir: str) -> dict:
    """Largest absolute and relative difference of trust.csv's values, per check and metric."""
    import numpy as np
    import pandas as pd

    keys = ["model", "method", "check", "metric", "stage"]
    a = pd.read_csv(Path(old_dir) / "trust.csv")
    b = pd.read_csv(Path(new_dir) / "trust.csv")
    for t in (a, b):  # an empty stage reads as missing
        t["stage"] = t["stage"].fillna("").astype(str)
    m = a.merge(b, on=keys, how="outer", suffixes=("_old", "_new"), indicator=True)
    unmatched = int((m["_merge"] != "both").sum())
    m = m[m["_merge"] == "both"]
    old, new = m["value_old"].to_numpy(float), m["value_new"].to_numpy(float)
    nan_mismatch = int((np.isnan(old) != np.isnan(new)).sum())
    ok = np.isfinite(old) & np.isfinite(new)
    absd = np.where(ok, np.abs(old - new), 0.0)
    reld = np.where(ok, absd / np.maximum(np.abs(old), 1e-12), 0.0)
    m = m.assign(abs_diff=absd, rel_diff=reld)
    per = {f"{c}/{me}": {"max_abs": float(g["abs_diff"].max()), "max_rel": float(g["rel_diff"].max())}
           for (c, me), g in m.groupby(["check", "metric"], sort=False)}
    return {"rows": int(len(m)), "unmatched_rows": unmatched, "nan_mismatch": nan_mismatch,
            "max_abs": float(absd.max()) if len(absd) else 0.0, "max_rel": float(reld.max()) if len(reld) else 0.0,
            "same_row_order": bool(len(a) == len(b) and (a[keys].to_numpy() == b[keys].to_numpy()).all()),
            "per_metric": per}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="100:150", help="START:END of built-in 07 (default: 50 frames)")
    ap.add_argument("--quick", action="store_true", help=f"frames {QUICK_FRAMES}")
    ap.add_argument("--previous", type=Path, default=None, help="the previous code (default: HEAD, exported)")
    ap.add_argument("--current", type=Path, default=REPO, help="the current code (default: this checkout)")
    ap.add_argument("--old-frames", default=None, help="run the previous code on this range only")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each, alternating")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "trust_bench.json")
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--paths-only", action="store_true", help="only the memory and lag checks on both paths")
    group.add_argument("--no-paths", action="store_true", help="only the whole trust runs")
    ap.add_argument("--memory-frames", default="100:110", help="frames of the memory check's path timing")
    ap.add_argument("--lag-frames", default="100:105", help="frames of the lag profile's path timing")
    args = ap.parse_args()
    frames = QUICK_FRAMES if args.quick else args.frames
    old_frames = args.old_frames or frames

    from avo_xai.results import machine_info

    paths = None
    if not args.no_paths:
        print("memory and lag checks on both paths ...", flush=True)
        load_paths = os.getloadavg()
        paths = path_bench(args.memory_frames, args.lag_frames, repeats=args.repeats)
        paths["load_average_before"] = [round(v, 2) for v in load_paths]
        paths["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
        print_paths(paths)
    if args.paths_only:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"command": "python benchmarks/trust_bench.py " + " ".join(sys.argv[1:]),
                                         "machine": machine_info(), "paths": paths}, indent=2))
        print(f"wrote {args.json}")
        return

    work = Path(tempfile.mkdtemp(prefix="trust-bench-"))
    previous = args.previous or export_head(work / "previous")
    load_before = os.getloadavg()
    plan = []
    for r in range(args.repeats):
        pair = [("old", old_frames), ("new", old_frames)]
        plan += pair if r % 2 == 0 else pair[::-1]
    if old_frames != frames:
        plan.append(("new", frames))
    runs: dict[tuple[str, str], list[dict]] = {}
    for i, (label, fr) in enumerate(plan):
        code = previous if label == "old" else args.current
        print(f"[{i + 1}/{len(plan)}] {label} code, frames {fr} ...", flush=True)
        found = run_one(code, fr, work, f"{label}-{fr.replace(':', '-')}-{i}")
        print(f"    {found['seconds']:.1f} s  {found['breakdown']}", flush=True)
        runs.setdefault((label, fr), []).append(found)

    def best(label, fr):
        return min(runs[(label, fr)], key=lambda r: r["seconds"])

    old, new = best("old", old_frames), best("new", old_frames)
    n_old = len(range(*map(int, old_frames.split(":"))))
    result = {
        "command": "python benchmarks/trust_bench.py " + " ".join(sys.argv[1:]),
        "trust_command": f"avo-xai trust --seq 07 --frames {old_frames} --no-cache --out DIR",
        "models": ["avo", "deepvo"], "methods": ["ig", "saliency", "input_x_gradient"],
        "frames": old_frames, "n_frames": n_old,
        "previous": str(previous), "current": str(args.current),
        "machine": machine_info(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
        "old_s": old["seconds"], "new_s": new["seconds"], "ratio": round(old["seconds"] / new["seconds"], 2),
        "old_runs_s": [r["seconds"] for r in runs[("old", old_frames)]],
        "new_runs_s": [r["seconds"] for r in runs[("new", old_frames)]],
        "breakdown_old_s": old["breakdown"], "breakdown_new_s": new["breakdown"],
        "trust_csv_difference": csv_difference(old["out"], new["out"]),
        "goal_s": GOAL_S, "goal_frames": 50,
        "paths": paths,
    }
    if old_frames != frames:
        full = best("new", frames)
        result.update({"new_full_frames": frames, "new_full_s": full["seconds"],
                       "breakdown_new_full_s": full["breakdown"]})
    print(f"trust, built-in 07 frames {old_frames} ({n_old} frames), avo + deepvo, ig / saliency / input_x_gradient:")
    print(f"  old  {result['old_s']:8.1f} s")
    print(f"  new  {result['new_s']:8.1f} s")
    print(f"  ratio {result['ratio']:.2f}x   (load average {result['load_average_before'][0]:.1f} before, "
          f"{result['load_average_after'][0]:.1f} after, {result['machine']['cores']} cores)")
    if old_frames != frames:
        print(f"  new on {frames}: {result['new_full_s']:.1f} s")
    if paths is not None:
        print_paths(paths)
    d = result["trust_csv_difference"]
    print(f"  trust.csv: {d['rows']} values, max abs difference {d['max_abs']:.3g}, max rel {d['max_rel']:.3g}, "
          f"{d['unmatched_rows']} unmatched, {d['nan_mismatch']} NaN mismatches")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        child(*sys.argv[2:])
    else:
        main()
