"""benchmarks/gpu_check.sh (issue 27): its CPU dry run goes through every step a GPU machine
will run (train with --tf32 off the GPU, evaluate, saliency, the engine against captum,
DeepVO-pytorch's LSTM, a 1-worker Ray run, trust) and writes a record of each."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STEPS = ("env", "train", "evaluate", "saliency", "ig_bench", "deepvo_pytorch", "ray", "trust")


@pytest.mark.slow
def test_the_gpu_check_dry_run_passes_every_step(tmp_path):
    out = tmp_path / "results"
    env = dict(os.environ, PYTHON=sys.executable, OMP_NUM_THREADS="1")
    run = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu_check.sh"), "--dry-run", "--out", str(out)],
                         capture_output=True, text=True, timeout=900, env=env, cwd=REPO)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    summary = json.loads((out / "gpu_check.json").read_text())
    assert summary["dry_run"] is True and summary["failed"] == [] and set(summary["steps"]) == set(STEPS)
    for step in STEPS:
        record = json.loads((out / f"gpu_{step}.json").read_text())
        if record.get("skipped"):
            assert step == "ray", record
            continue
        assert record["exit_status"] == 0 and record["device"] == "cpu" and record["seconds"] > 0, record
    saliency = json.loads((out / "gpu_saliency.json").read_text())
    assert all(t["seconds_per_frame"] > 0 for t in saliency["timings"].values())
    bench = json.loads((out / "gpu_ig_bench.json").read_text())["ig_bench"]
    assert bench  # the engine-against-captum figures


def test_without_cuda_the_real_run_refuses_in_one_line(tmp_path):
    env = dict(os.environ, PYTHON=sys.executable, CUDA_VISIBLE_DEVICES="")
    run = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu_check.sh"), "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
    assert run.returncode == 2 and "--dry-run" in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def _ig_bench():
    """benchmarks/ig_bench.py as a module (it is a script, not part of the package)."""
    import importlib.util

    if "ig_bench" not in sys.modules:
        spec = importlib.util.spec_from_file_location("ig_bench", REPO / "benchmarks" / "ig_bench.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["ig_bench"] = module  # its dataclasses look their module up while it loads
        spec.loader.exec_module(module)
    return sys.modules["ig_bench"]


def test_the_agreement_ratio_is_judged_only_above_the_float32_floor():
    """Issue 34: on an AVX2-only CPU the dry run's toy size gave the engine 8.95e-6 and naive captum
    3.70e-6 from float64 (ratio 2.42): both float32 rounding, which the ratio target must not judge.
    A real regression above the floor still fails it, and the absolute target is always judged."""
    bench = _ig_bench()
    noise = bench.Agreement(engine=8.95e-6, naive=3.70e-6)
    assert noise.passed and noise.within_max and not noise.ratio_judged
    regression = bench.Agreement(engine=6e-4, naive=1e-4)  # within 1.5e-3, but 6x naive
    assert regression.ratio_judged and not regression.within_ratio and not regression.passed
    assert not bench.Agreement(engine=2e-3, naive=2e-3).passed  # the absolute target
    assert bench.Agreement(engine=1.2e-4, naive=1e-4).passed  # above the floor, within 1.5x
