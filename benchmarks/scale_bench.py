"""Sharded attribution on one machine: 1 against 2 Ray workers, side by side, and the peak memory
of a run against its number of frames, before and after streaming.

    python benchmarks/scale_bench.py [--frames 40] [--steps 50] [--shard-frames 10]
                                     [--memory-frames 50,500] [--old-commit REV] [--json PATH]

Throughput: the shipped AVO on built-in sequence 07, frames 1..N, no attribution cache, the same
shard plan in every run: serial in this process (one torch thread, as a Ray worker has), Ray
with 1 worker and Ray with 2. For each it prints frames per second, the speed-up over serial
and the driver's overhead per shard (wall time minus the workers' busy time, spread over the
shards: scheduling, transfer of the frames' files, writing them).

Memory: ``avo-xai saliency`` in a child process for each frame count (--steps 4: memory does not
depend on the steps), peak resident memory from the kernel's rusage, and the slope in MB per
frame. With --old-commit the same commands run on that commit's code (a git worktree), so the
figures before and after streaming come from one run on one machine.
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


def throughput(frames: int, steps: int, shard_frames: int) -> list[dict]:
    import torch

    from avo_xai.analyses.saliency import run_saliency
    from avo_xai.attribution.engine import AttributionSettings
    from avo_xai.cluster import RayRunner, SerialRunner
    from avo_xai.data.builtin import ensure_builtin
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.models.registry import load_model

    torch.set_num_threads(1)
    root = ensure_builtin(["07"], progress=False)
    seq = KittiOdometry(root).sequence("07")
    model, ckpt = load_model("avo", "cpu")
    models = {"avo": (model, ckpt)}
    settings = AttributionSettings(steps=steps, warn_above=float("inf"))
    rng = range(1, frames + 1)
    rows = []
    for label, make in (("serial", SerialRunner), ("ray, 1 worker", lambda: RayRunner(workers=1)),
                        ("ray, 2 workers", lambda: RayRunner(workers=2))):
        t0 = time.perf_counter()
        runner = make()
        start = time.perf_counter() - t0
        try:
            run = run_saliency(models, seq, rng, settings, progress=False, runner=runner, shard_frames=shard_frames)
        finally:
            runner.close()
        busy = sum(s["seconds"] for s in run.shards)
        n = len(run.shards)
        first = min(s["started"] for s in run.shards)  # the context pass and the first task's start
        rows.append({"runner": label, "workers": runner.workers, "frames": frames, "shards": n,
                     "wall_s": round(run.wall_seconds, 2), "start_s": round(start, 2),
                     "frames_per_s": round(frames / run.wall_seconds, 3),
                     "driver_overhead_per_shard_s": round(max(0.0, run.wall_seconds - busy / runner.workers) / n, 3),
                     "first_shard_start_s": round(first, 3),
                     "overhead_per_shard_after_start_s": round(
                         max(0.0, run.wall_seconds - first - busy / runner.workers) / n, 3),
                     "worker_seconds_per_frame": round(busy / frames, 3)})
        print(f"{label:16s} {rows[-1]['frames_per_s']:.3f} frames/s, wall {run.wall_seconds:.1f} s "
              f"(+{start:.1f} s to start), {busy / frames:.3f} worker-s/frame, driver overhead "
              f"{rows[-1]['driver_overhead_per_shard_s']:.3f} s/shard ({first:.2f} s before the first shard "
              f"starts, then {rows[-1]['overhead_per_shard_after_start_s']:.3f} s/shard)", flush=True)
    base = rows[0]["frames_per_s"]
    for r in rows:
        r["speedup_vs_serial"] = round(r["frames_per_s"] / base, 3)
    print("speed-up over serial: " + ", ".join(f"{r['runner']} x{r['speedup_vs_serial']:.2f}" for r in rows))
    return rows


def _peak_rss_mb(cmd: list[str], env: dict, cwd: Path) -> tuple[float, float]:
    """Peak resident memory (MB) and seconds of ``cmd`` in a fresh child (rusage of that child only)."""
    probe = ("import resource, subprocess, sys, json, time; t=time.time(); "
             "r=subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True); "
             "print(json.dumps([resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, time.time()-t, r.returncode, "
             "r.stderr[-600:]]))")
    # run outside the repository: a child started in it would import the package from the
    # working directory, whatever PYTHONPATH names
    out = subprocess.run([sys.executable, "-c", probe, *cmd], env=env, capture_output=True, text=True, check=True,
                         cwd=cwd)
    kb, seconds, rc, err = json.loads(out.stdout.strip().splitlines()[-1])
    if rc != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed: {err}")
    return kb / 1024.0, seconds


def memory(counts: list[int], old_commit: str | None) -> list[dict]:
    codes = [("current", None)]
    tmp = Path(tempfile.mkdtemp(prefix="scale-bench-"))
    if old_commit:
        tree = tmp / "old"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), old_commit],
                       check=True, capture_output=True)
        codes.append((f"before streaming ({old_commit})", tree))
    rows = []
    try:
        for label, tree in codes:  # which code each child ran
            env = dict(os.environ, **({"PYTHONPATH": str(tree)} if tree is not None else {}))
            where = subprocess.run([sys.executable, "-c", "import avo_xai; print(avo_xai.__file__)"], env=env, cwd=tmp,
                                   capture_output=True, text=True).stdout.strip()
            print(f"{label}: avo_xai from {where}")
            rows.append({"code": label, "package": where})
        for n in counts:
            for label, tree in codes:
                env = dict(os.environ, OMP_NUM_THREADS="1")
                if tree is not None:
                    env["PYTHONPATH"] = str(tree)
                out = tmp / f"out-{n}-{label[:7]}"
                cmd = [sys.executable, "-m", "avo_xai.cli.main", "saliency", "--seq", "07", "--frames", f"1:{n + 1}",
                       "--models", "avo", "--steps", "4", "--no-cache", "--out", str(out)]
                mb, seconds = _peak_rss_mb(cmd, env, tmp)
                size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20
                report = (out / "report.html").stat().st_size / 2**20
                rows.append({"code": label, "frames": n, "peak_rss_mb": round(mb, 1), "seconds": round(seconds, 1),
                             "result_mb": round(size, 1), "report_mb": round(report, 2)})
                print(f"{label:30s} {n:5d} frames: peak {mb:7.1f} MB in {seconds:6.1f} s, report.html "
                      f"{report:.2f} MB", flush=True)
    finally:
        if old_commit:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tmp / "old")],
                           capture_output=True)
    for label, _ in codes:
        pts = sorted((r["frames"], r["peak_rss_mb"]) for r in rows if r["code"] == label and "frames" in r)
        for (n0, m0), (n1, m1) in zip(pts, pts[1:]):
            slope = (m1 - m0) / (n1 - n0)
            rows.append({"code": label, "from_frames": n0, "to_frames": n1, "slope_mb_per_frame": round(slope, 4)})
            print(f"{label}: {slope:.4f} MB per frame from {n0} to {n1} frames")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--shard-frames", type=int, default=10)
    ap.add_argument("--memory-frames", default="50,500")
    ap.add_argument("--old-commit", default=None)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "scale_bench.json")
    a = ap.parse_args(argv)
    from avo_xai.results import machine_info

    out = {"machine": machine_info(), "settings": vars(a) | {"json": str(a.json)}}
    if not a.skip_throughput:
        out["throughput"] = throughput(a.frames, a.steps, a.shard_frames)
    counts = [int(c) for c in a.memory_frames.split(",") if c.strip()]
    if counts:
        out["memory"] = memory(counts, a.old_commit)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=1))
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
