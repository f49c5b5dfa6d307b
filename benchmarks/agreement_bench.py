"""What scoring the maps against the interventions costs (issue 36, item 5): 50 frames of built-in
07, both shipped models, ig, saliency and input_x_gradient, at most 5 objects a frame, caches cold.

    python benchmarks/agreement_bench.py [--frames 100:150] [--models avo,deepvo] [--label NAME]

Runs `avo-xai counterfactual --edit remove-each-object --agreement ...` in this process with
the attribution and render caches off, and prints the wall time beside the CPU time of the
process (user + system): on a machine shared with other work the wall time grows, the CPU time
much less, and on the idle two-core machine the wall time is about the CPU time over the cores
torch keeps busy. Writes benchmarks/results/agreement_bench_<label>.json and copies the run's
agreement tables beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_MINUTES = 15.0


def _cpu_seconds() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="100:150")
    ap.add_argument("--models", default="avo,deepvo")
    ap.add_argument("--methods", default="ig,saliency,input_x_gradient")
    ap.add_argument("--max-objects", default="5")
    ap.add_argument("--label", default="shipped")
    a = ap.parse_args()
    from avo_xai.cli.main import main as cli
    from avo_xai.data.builtin import ensure_builtin

    ensure_builtin(["07"])  # rendering the sequence itself is not part of the cost
    out = Path(tempfile.mkdtemp(prefix="agreement-bench-")) / "run"
    load = os.getloadavg()
    t0, c0 = time.perf_counter(), _cpu_seconds()
    rc = cli(["counterfactual", "--seq", "07", "--frames", a.frames, "--edit", "remove-each-object", "--agreement",
              a.methods, "--max-objects", a.max_objects, "--models", a.models, "--no-cache", "--out", str(out)])
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    if rc != 0:
        raise SystemExit(f"the run failed (exit {rc})")
    manifest = json.loads((out / "manifest.json").read_text())
    record = {"command": manifest.get("command"), "frames": a.frames, "models": a.models, "methods": a.methods,
              "max_objects": int(a.max_objects), "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
              "wall_minutes": round(wall / 60, 2), "target_minutes": TARGET_MINUTES,
              "meets_target": wall / 60 <= TARGET_MINUTES, "load_average_at_start": [round(v, 2) for v in load],
              "cores": os.cpu_count(), "machine": platform.processor() or platform.machine(),
              "per_model_seconds": manifest.get("timings")}
    results = ROOT / "benchmarks" / "results" / f"agreement_{a.label}"
    results.mkdir(parents=True, exist_ok=True)
    for name in ("agreement.csv", "agreement_differences.csv", "class_timeline.csv", "effect_summary.csv",
                 "manifest.json"):
        if (out / name).is_file():
            shutil.copy(out / name, results / name)
    (ROOT / "benchmarks" / "results" / f"agreement_bench_{a.label}.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"remove-each-object + agreement, {a.frames}, {a.models}, {a.methods}, <= {a.max_objects} objects a frame:")
    print(f"  wall {wall / 60:.2f} min (target {TARGET_MINUTES:g} min: {'met' if record['meets_target'] else 'MISSED'}), "
          f"CPU {cpu / 60:.2f} min, load average at start {load[0]:.1f} on {os.cpu_count()} cores")
    print(f"  tables in {results}")


if __name__ == "__main__":
    main()
