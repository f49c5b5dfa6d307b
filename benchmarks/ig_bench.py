"""Integrated gradients per frame: the avo-xai engine against captum used naively and against
the fp32 compute bound, measured side by side in one run.

    python benchmarks/ig_bench.py [--config paper] [--size 192x640] [--steps 50] [--device cpu]

- naive: captum IntegratedGradients on the model as it comes (weights requiring grad,
  internal_batch_size=1, fp32 eager, contiguous layout);
- engine: avo_xai.attribution.SequenceIG (a frozen copy with BatchNorm folded, channels_last, the
  path integrated after the affine first convolution, LSTM cells, a few steps a batch);
- matched: naive's layout and order of operations (contiguous, BatchNorm unfused, path in input
  space), only frozen and batched: how close float32 gets when nothing but the batching changes;
- bound: FLOPs of one forward pass plus input gradient (torch's FlopCounterMode) x steps,
  divided by the measured float32 matmul rate.
Timings are interleaved in one process (naive, engine, matmul rate, repeated; the best of each
counts), because this machine's speed drifts by tens of percent within minutes. Also: relative L2
of engine vs naive and of both vs a float64 reference, peak memory of each (separate processes),
and the cost of 2N frames against N (context pass included). Prints a table; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch


def naive_attribution(model, prev, cur, state, target, baseline_prev, baseline_cur, steps: int,
                      internal_batch: int = 1):
    """captum used the plain way (weights requiring grad, batch of one step, no layout tuning):
    the benchmark's reference (run in float64 with a larger batch, its ground truth)."""
    def forward(p, c_, h, c):
        xi, _ = model.step(torch.cat([p, c_], dim=1), (h, c))
        return target(xi)

    from captum.attr import IntegratedGradients

    ig = IntegratedGradients(forward)
    return ig.attribute((prev, cur), baselines=(baseline_prev, baseline_cur), additional_forward_args=state,
                        n_steps=steps, internal_batch_size=internal_batch, return_convergence_delta=True)


def build(config: str, arch: str, size, device: str):
    from avo_xai.models import CONFIGS, VONet
    from avo_xai.models.checkpoint import Checkpoint

    torch.manual_seed(0)
    model = VONet(arch, CONFIGS[config].with_input_size(size))
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():  # BatchNorm statistics of real-looking input; attention switched on
        for bn in bns:
            bn.reset_running_stats()
            bn.momentum = None
        model.train()
        model(torch.rand(1, 2, 6, *size) - 0.5)
        model.eval()
        if model.attention is not None:
            model.attention.gamma.fill_(0.5)
    ckpt = Checkpoint(arch=arch, config=model.config, state_dict=model.state_dict(), target_mean=np.zeros(6),
                      target_cov=np.eye(6), sha256="bench")
    return model.to(device), ckpt


def frames(n: int, size, seed: int = 0) -> torch.Tensor:
    """n+1 consecutive frames (1, 3, H, W) each: built-in sequence 07 if rendered, else noise."""
    try:
        from avo_xai.data.builtin import builtin_dir
        from avo_xai.data.frames import to_model_input
        from avo_xai.data.kitti import KittiOdometry

        seq = KittiOdometry(builtin_dir()).sequence("07")
        return torch.stack([torch.from_numpy(to_model_input(seq.load_rgb(100 + k), size)) for k in range(n + 1)])
    except Exception:
        g = torch.Generator().manual_seed(seed)
        return torch.rand(n + 1, 3, *size, generator=g) - 0.5


def best_of(repeats: int, fn):
    """(seconds of the fastest of ``repeats`` calls, the last result): this machine's timings
    vary by tens of percent from run to run."""
    times = []
    for _ in range(max(1, repeats)):
        t = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t)
    return min(times), result


def matmul_rate(device: str) -> float:
    n = 2048
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    for _ in range(3):
        a @ b
    reps, t = 10, time.perf_counter()
    for _ in range(reps):
        a @ b
    if device == "cuda":
        torch.cuda.synchronize()
    return 2 * n**3 * reps / (time.perf_counter() - t)


def flops_per_step(model, size, device: str) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    for p in model.parameters():
        p.requires_grad_(False)
    x = (torch.rand(1, 6, *size, device=device) - 0.5).requires_grad_(True)
    state = model.zero_state(1, x)
    with FlopCounterMode(display=False) as fc:
        xi, _ = model.step(x, state)
        xi[:, 2].sum().backward()  # autograd.grad on a leaf is not supported under FlopCounterMode
    return float(fc.get_total_flops())


def run_naive(model, prev, cur, state, steps):
    from avo_xai.attribution.targets import make_target

    (a_prev, a_cur), _ = naive_attribution(model, prev, cur, state, make_target("tz"),
                                           torch.full_like(prev, -0.5), torch.full_like(cur, -0.5), steps)
    return torch.cat([a_prev, a_cur], 1)


def child(args) -> None:
    """Measure one method in a fresh process (peak memory is per process)."""
    size = tuple(args.size_hw)
    torch.set_num_threads(args.threads)
    model, ckpt = build(args.config, args.arch, size, args.device)
    f = frames(2, size)
    prev, cur = f[0:1].to(args.device), f[1:2].to(args.device)
    state = model.zero_state(1, prev)
    method_runner(args.child, model, ckpt, prev, cur, state, args.steps)()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if args.device == "cuda":
        peak = torch.cuda.max_memory_allocated()
    Path(args.out + ".json").write_text(json.dumps({"peak_bytes": peak}))


def method_runner(method: str, model, ckpt, prev, cur, state, steps: int):
    """A callable that attributes the pair once with ``method`` and returns (1, 6, H, W)."""
    if method == "naive":
        for p in model.parameters():
            p.requires_grad_(True)  # captum on the model as it comes
        return lambda: run_naive(model, prev, cur, state, steps)
    if method in ("fp64", "matched"):  # naive's layout and order of operations, only frozen and batched;
        # fp64: the same in float64, the reference
        from avo_xai.attribution.targets import make_target

        if method == "fp64":
            model, prev, cur, state = model.double(), prev.double(), cur.double(), tuple(t.double() for t in state)
        for p in model.parameters():
            p.requires_grad_(False)
        return lambda: torch.cat(naive_attribution(model, prev, cur, state, make_target("tz"), torch.full_like(prev, -0.5),
                                                   torch.full_like(cur, -0.5), steps, internal_batch=5)[0], 1)
    from avo_xai.attribution.engine import IGSettings, SequenceIG

    eng = SequenceIG(model, ckpt, IGSettings(target="tz", baseline="black", steps=steps))

    def run_engine():
        fa = eng.attribute_frame(prev, cur, state, 1)
        return torch.cat([torch.from_numpy(fa.prev), torch.from_numpy(fa.cur)])[None]
    run_engine.engine = eng
    return run_engine


def linearity(args) -> dict:
    """Engine time for N and 2N frames of a sequence, context pass included."""
    from avo_xai.attribution.engine import IGSettings, SequenceIG
    from avo_xai.inference.frames import FrameStack

    size = tuple(args.size_hw)
    model, ckpt = build(args.config, args.arch, size, args.device)
    eng = SequenceIG(model, ckpt, IGSettings(target="tz", steps=args.steps))
    f = frames(2 * args.frames + 1, size)
    stack = FrameStack(sequence=type("S", (), {"seq": "bench"})(), frames=range(len(f)), size=size,
                       data=((f + 0.5) * 255).round().clamp(0, 255).to(torch.uint8).numpy())
    eng.explain(stack, range(1, 2), progress=False)  # warm-up
    out = {args.frames: float("inf"), 2 * args.frames: float("inf")}
    for _ in range(max(1, args.repeats)):  # interleaved, as the method timings
        for n in out:
            secs, _ = best_of(1, lambda n=n: eng.explain(stack, range(1, 1 + n), progress=False))
            out[n] = min(out[n], secs)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description="IG engine benchmark")
    ap.add_argument("--config", default="paper")
    ap.add_argument("--arch", default="avo")
    ap.add_argument("--size", default="192x640")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--frames", type=int, default=2, help="N of the linearity check (N and 2N frames)")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs of each measurement (the best counts)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--json", default="benchmarks/results/ig_bench.json")
    ap.add_argument("--no-fp64", action="store_true", help="skip the float64 reference (about a minute)")
    ap.add_argument("--child", choices=["naive", "engine"], help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.size_hw = [int(v) for v in args.size.split("x")]
    if args.child:
        child(args)
        return
    torch.set_num_threads(args.threads)
    tmp = Path(args.json).parent
    tmp.mkdir(parents=True, exist_ok=True)
    peaks = {}
    for method in ("naive", "engine"):  # peak memory: one fresh process each
        out = str(tmp / f"_ig_{method}")
        cmd = [sys.executable, __file__, "--child", method, "--out", out, "--config", args.config, "--arch", args.arch,
               "--size", args.size, "--steps", str(args.steps), "--device", args.device, "--threads", str(args.threads)]
        subprocess.run(cmd, check=True)
        peaks[method] = json.loads(Path(out + ".json").read_text())["peak_bytes"]
    size = tuple(args.size_hw)
    f = frames(2, size)
    prev, cur = f[0:1].to(args.device), f[1:2].to(args.device)
    runners = {}
    for method in ("naive", "engine", "matched"):
        model, ckpt = build(args.config, args.arch, size, args.device)
        runners[method] = method_runner(method, model, ckpt, prev, cur, model.zero_state(1, prev), args.steps)
    t = time.perf_counter()
    runners["engine"]()  # warm-up
    warm = time.perf_counter() - t
    eng = runners["engine"].engine
    batch, compiled = eng.auto_batch, eng.compiled
    times = {"naive": [], "engine": [], "matched": []}
    rates, attrs = [], {}
    for _ in range(max(1, args.repeats)):  # interleaved: the machine's drift hits both alike
        for method, run in runners.items():
            secs, attrs[method] = best_of(1, run)
            times[method].append(secs)
        rates.append(matmul_rate(args.device))
    model, _ = build(args.config, args.arch, size, args.device)
    flops = flops_per_step(model, size, args.device)
    rate = max(rates)
    bound = flops * args.steps / rate
    a, b = attrs["engine"].detach().cpu().numpy(), attrs["naive"].detach().cpu().numpy()
    rel_l2 = float(np.linalg.norm(a - b) / np.linalg.norm(b))
    rel_l2_matched = float(np.linalg.norm(attrs["matched"].detach().cpu().numpy() - b) / np.linalg.norm(b))
    fp64 = {}
    if not args.no_fp64:  # how far each float32 result is from the float64 one
        model, ckpt = build(args.config, args.arch, size, args.device)
        ref = method_runner("fp64", model, ckpt, prev, cur, model.zero_state(1, prev), args.steps)().cpu().numpy()
        fp64 = {m: float(np.linalg.norm(x - ref) / np.linalg.norm(ref)) for m, x in (("naive", b), ("engine", a))}
    lin = linearity(args)
    n1, n2 = sorted(lin)
    naive_s, engine_s = min(times["naive"]), min(times["engine"])
    gib = 2.0**30
    table = [
        ("naive captum (batch 1, eager)", naive_s, peaks["naive"] / gib),
        ("avo-xai engine", engine_s, peaks["engine"] / gib),
        ("fp32 compute bound", bound, float("nan")),
        ("naive's layout, frozen, batch 5", min(times["matched"]), float("nan")),
    ]
    print(f"IG of {args.arch}/{args.config} at {args.size}, {args.steps} steps, {args.device}, {args.threads} threads")
    print(f"{'method':34s} {'s/frame':>9s} {'peak GiB':>9s}")
    for name, s, m in table:
        print(f"{name:34s} {s:9.2f} {m:9.2f}")
    print(f"engine speed-up over naive: {naive_s / engine_s:.2f}x (target >= 2)")
    print(f"engine at {100 * bound / engine_s:.0f}% of the compute bound (target >= 70%, aim 90%)")
    print(f"relative L2 engine vs naive: {rel_l2:.2e} (target <= 1e-3)")
    print(f"relative L2 naive's layout (frozen, batch 5) vs naive: {rel_l2_matched:.2e}, "
          f"{naive_s / min(times['matched']):.2f}x faster than naive")
    if fp64:
        print(f"relative L2 to float64 IG: naive {fp64['naive']:.2e}, engine {fp64['engine']:.2e}")
    print(f"{n2} frames vs {n1} frames incl. context: {lin[n2]:.1f} s / {lin[n1]:.1f} s = {lin[n2] / lin[n1]:.2f}x (target <= 2.1)")
    print(f"engine internal batch {int(batch)} steps, torch.compile {'on' if compiled else 'off'} "
          f"(cold compile and first frame {warm:.1f} s); forward+input-gradient {flops / 1e9:.1f} GFLOP per step, "
          f"matmul {rate / 1e9:.0f} GFLOP/s")
    Path(args.json).write_text(json.dumps({
        "config": args.config, "arch": args.arch, "size": args.size, "steps": args.steps, "device": args.device,
        "threads": args.threads, "naive_s_per_frame": naive_s, "engine_s_per_frame": engine_s,
        "compute_bound_s_per_frame": bound, "speedup": naive_s / engine_s, "fraction_of_bound": bound / engine_s,
        "relative_l2": rel_l2, "relative_l2_to_fp64": fp64,
        "matched_layout": {"s_per_frame": min(times["matched"]), "relative_l2_to_naive": rel_l2_matched}, "timings_s": times, "matmul_gflops_runs": [
            r / 1e9 for r in rates], "peak_gib": {"naive": peaks["naive"] / gib, "engine": peaks["engine"] / gib},
        "linearity": {str(k): v for k, v in lin.items()}, "linearity_ratio": lin[n2] / lin[n1],
        "gflop_per_step": flops / 1e9, "matmul_gflops": rate / 1e9, "internal_batch": int(batch),
        "compiled": bool(compiled), "warmup_s": float(warm), "torch": torch.__version__}, indent=2))
    for f in tmp.glob("_ig_*"):
        f.unlink()


if __name__ == "__main__":
    from avo_xai.errors import AvoXaiError

    try:
        main()
    except AvoXaiError as err:  # e.g. --device cuda on a machine without CUDA
        sys.exit(f"{Path(__file__).name}: error: {err}")
