"""Training speed: one optimiser step in float32 against the encoder under bfloat16 autocast.

    python benchmarks/train_bench.py [--config small] [--arch avo] [--threads 1] [--repeats 5]

Times forward, the paper's loss, backward and the Adam step on the shipped models' batches
(24 windows of 4 pairs at the configuration's input size), fp32 and bf16 interleaved in one
process because this machine's speed drifts within minutes. Prints ms per step, pairs per second
and the ratio, and writes them as JSON. bf16 pays off on CPUs with AMX or AVX512-BF16; elsewhere
autocast emulates it and is slower.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from avo_xai.geometry import se3_exp
from avo_xai.models import CONFIGS, VONet
from avo_xai.training.loss import PaperLoss
from avo_xai.results import machine_info



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--arch", default="avo")
    ap.add_argument("--batch-size", type=int, default=24)
    ap.add_argument("--window", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="1: as the shipped models were trained, side by side")
    ap.add_argument("--json", default="benchmarks/results/train_bench.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = CONFIGS[args.config]
    model = VONet(args.arch, config).to(memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    rng = np.random.default_rng(0)
    scale = np.array([0.01, 0.01, 0.4, 0.002, 0.02, 0.002])
    criterion = PaperLoss(np.diag(scale ** 2))
    pairs = torch.rand(args.batch_size, args.window, 6, *config.input_size) - 0.5
    T = se3_exp(torch.as_tensor(rng.normal(size=(args.batch_size, args.window, 6)) * scale, dtype=torch.float32))
    variants = {"fp32": None, "bf16": torch.bfloat16}

    def step(dtype) -> None:
        xi, _ = model(pairs, encoder_dtype=dtype)
        loss = criterion(xi, T).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for dtype in variants.values():  # warm-up: oneDNN primitive creation
        step(dtype)
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, dtype in variants.items():
            t = time.perf_counter()
            step(dtype)
            times[name].append(time.perf_counter() - t)
    n_pairs = args.batch_size * args.window
    best = {k: min(v) for k, v in times.items()}
    result = {
        "config": args.config, "arch": args.arch, "threads": args.threads, "batch": [args.batch_size, args.window],
        "input_size": list(config.input_size), "torch": torch.__version__,
        "machine": machine_info(),
        "ms_per_step": {k: round(v * 1e3, 1) for k, v in best.items()},
        "ms_per_step_median": {k: round(float(np.median(v)) * 1e3, 1) for k, v in times.items()},
        "pairs_per_s": {k: round(n_pairs / v, 1) for k, v in best.items()},
        "speedup_bf16": round(best["fp32"] / best["bf16"], 2),
    }
    print(f"{args.arch}/{args.config} at {config.input_size[0]}x{config.input_size[1]}, batch {args.batch_size} x "
          f"{args.window} pairs, {args.threads} thread(s), best of {args.repeats}")
    for k in variants:
        print(f"  {k}: {result['ms_per_step'][k]:8.1f} ms a step  ({result['pairs_per_s'][k]:.0f} pairs/s)")
    print(f"  bf16 speed-up: {result['speedup_bf16']:.2f}x  ({result['machine']['cpu']}, hardware bfloat16: "
          f"{result['machine']['hardware_bf16']})")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
