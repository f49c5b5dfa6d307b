"""Integrated gradients per frame: the avo-xai engine against captum used naively and against
the fp32 compute bound, measured side by side in one run.

    python benchmarks/ig_bench.py [--config paper] [--size 192x640] [--steps 50] [--device cpu]

- naive: captum IntegratedGradients on the model as it comes (weights requiring grad,
  internal_batch_size=1, fp32 eager, contiguous layout);
- engine: avo_xai.attribution.SequenceIG (frozen weights, channels_last, memory-bounded internal
  batch of a few steps; torch.compile stays off: no faster here, 85 s to compile);
- bound: FLOPs of one forward pass plus input gradient (torch's FlopCounterMode) x steps,
  divided by the measured float32 matmul rate.
Also: relative L2 difference engine vs naive, peak memory of each (separate processes), and the
cost of 2N frames against N (context pass included). Prints a table; writes JSON.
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
    from avo_xai.attribution.engine import naive_attribution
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
    if args.child == "naive":
        for p in model.parameters():
            p.requires_grad_(True)  # captum on the model as it comes
        secs, attr = best_of(args.repeats, lambda: run_naive(model, prev, cur, state, args.steps))
    else:
        from avo_xai.attribution.engine import IGSettings, SequenceIG

        eng = SequenceIG(model, ckpt, IGSettings(target="tz", baseline="black", steps=args.steps))
        t = time.perf_counter()
        eng.attribute_frame(prev, cur, state, 1)  # warm-up (compile)
        warm = time.perf_counter() - t
        secs, fa = best_of(args.repeats, lambda: eng.attribute_frame(prev, cur, state, 1))
        attr = torch.cat([torch.from_numpy(fa.prev), torch.from_numpy(fa.cur)])[None]
        np.save(args.out + ".warm.npy", np.array([warm, eng.auto_batch, float(eng.compiled)]))
    np.save(args.out, attr.detach().cpu().numpy())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if args.device == "cuda":
        peak = torch.cuda.max_memory_allocated()
    Path(args.out + ".json").write_text(json.dumps({"seconds": secs, "peak_bytes": peak}))


def linearity(args) -> dict:
    """Engine time for N and 2N frames of a sequence, context pass included."""
    from avo_xai.attribution.engine import IGSettings, SequenceIG
    from avo_xai.data.kitti import KittiSequence
    from avo_xai.inference.frames import FrameStack

    size = tuple(args.size_hw)
    model, ckpt = build(args.config, args.arch, size, args.device)
    eng = SequenceIG(model, ckpt, IGSettings(target="tz", steps=args.steps))
    f = frames(2 * args.frames + 1, size)
    stack = FrameStack(sequence=type("S", (), {"seq": "bench"})(), frames=range(len(f)), size=size,
                       data=((f + 0.5) * 255).round().clamp(0, 255).to(torch.uint8).numpy())
    eng.explain(stack, range(1, 2), progress=False)  # warm-up
    out = {}
    for n in (args.frames, 2 * args.frames):
        out[n], _ = best_of(args.repeats, lambda n=n: eng.explain(stack, range(1, 1 + n), progress=False))
    del KittiSequence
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
    results = {}
    for method in ("naive", "engine"):
        out = str(tmp / f"_ig_{method}.npy")
        cmd = [sys.executable, __file__, "--child", method, "--out", out, "--config", args.config, "--arch", args.arch,
               "--size", args.size, "--steps", str(args.steps), "--device", args.device, "--threads", str(args.threads),
               "--repeats", str(args.repeats)]
        subprocess.run(cmd, check=True)
        results[method] = json.loads(Path(out + ".json").read_text())
        results[method]["attr"] = np.load(out)
    warm, batch, compiled = np.load(str(tmp / "_ig_engine.npy") + ".warm.npy")
    size = tuple(args.size_hw)
    model, _ = build(args.config, args.arch, size, args.device)
    flops = flops_per_step(model, size, args.device)
    rate = matmul_rate(args.device)
    bound = flops * args.steps / rate
    a, b = results["engine"]["attr"], results["naive"]["attr"]
    rel_l2 = float(np.linalg.norm(a - b) / np.linalg.norm(b))
    lin = linearity(args)
    n1, n2 = sorted(lin)
    naive_s, engine_s = results["naive"]["seconds"], results["engine"]["seconds"]
    gib = 2.0**30
    table = [
        ("naive captum (batch 1, eager)", naive_s, results["naive"]["peak_bytes"] / gib),
        ("avo-xai engine", engine_s, results["engine"]["peak_bytes"] / gib),
        ("fp32 compute bound", bound, float("nan")),
    ]
    print(f"IG of {args.arch}/{args.config} at {args.size}, {args.steps} steps, {args.device}, {args.threads} threads")
    print(f"{'method':34s} {'s/frame':>9s} {'peak GiB':>9s}")
    for name, s, m in table:
        print(f"{name:34s} {s:9.2f} {m:9.2f}")
    print(f"engine speed-up over naive: {naive_s / engine_s:.2f}x (target >= 2)")
    print(f"engine at {100 * bound / engine_s:.0f}% of the compute bound (target >= 70%, aim 90%)")
    print(f"relative L2 engine vs naive: {rel_l2:.2e} (target <= 1e-3)")
    print(f"{n2} frames vs {n1} frames incl. context: {lin[n2]:.1f} s / {lin[n1]:.1f} s = {lin[n2] / lin[n1]:.2f}x (target <= 2.1)")
    print(f"engine internal batch {int(batch)} steps, torch.compile {'on' if compiled else 'off'} "
          f"(cold compile and first frame {warm:.1f} s); forward+input-gradient {flops / 1e9:.1f} GFLOP per step, "
          f"matmul {rate / 1e9:.0f} GFLOP/s")
    Path(args.json).write_text(json.dumps({
        "config": args.config, "arch": args.arch, "size": args.size, "steps": args.steps, "device": args.device,
        "threads": args.threads, "naive_s_per_frame": naive_s, "engine_s_per_frame": engine_s,
        "compute_bound_s_per_frame": bound, "speedup": naive_s / engine_s, "fraction_of_bound": bound / engine_s,
        "relative_l2": rel_l2, "peak_gib": {"naive": results["naive"]["peak_bytes"] / gib,
                                            "engine": results["engine"]["peak_bytes"] / gib},
        "linearity": {str(k): v for k, v in lin.items()}, "linearity_ratio": lin[n2] / lin[n1],
        "gflop_per_step": flops / 1e9, "matmul_gflops": rate / 1e9, "internal_batch": int(batch),
        "compiled": bool(compiled), "warmup_s": float(warm), "torch": torch.__version__}, indent=2))
    for f in tmp.glob("_ig_*"):
        f.unlink()


if __name__ == "__main__":
    main()
