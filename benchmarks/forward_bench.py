"""Forward-only speed of one recurrent step: torch eager against onnxruntime, side by side.

    python benchmarks/forward_bench.py [--config paper] [--size 192x640] [--batch 1] [--repeats 30]

Prints ms per step for both backends and the ratio (target: onnxruntime at least 1.8x faster
for the paper configuration at 192x640), and writes the figures as JSON. ``--batch``: pairs a
step (the trust checks' curves send 64 at a time).
"""

from __future__ import annotations

import argparse
import sys
import copy
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from avo_xai.models import CONFIGS, VONet
from avo_xai.models.onnx_cache import onnx_session
from avo_xai.models.vonet.onnx import export_step
from avo_xai.results import machine_info


def _time(fn, repeats: int) -> tuple[float, float]:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3, float(np.percentile(times, 90)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="paper")
    ap.add_argument("--arch", default="avo")
    ap.add_argument("--size", default="192x640")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--device", default="cpu", help="where torch runs (onnxruntime: the CPU)")
    ap.add_argument("--json", default="benchmarks/results/forward_bench.json")
    args = ap.parse_args()
    from avo_xai._device import resolve_device

    device = resolve_device(args.device)
    h, w = (int(v) for v in args.size.split("x"))
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = VONet(args.arch, CONFIGS[args.config]).eval()
    if model.attention is not None:
        with torch.no_grad():
            model.attention.gamma.fill_(0.5)
    pair = torch.rand(args.batch, 6, h, w) - 0.5
    state = model.zero_state(args.batch, pair)

    on_device = copy.deepcopy(model).to(device)
    pair_d, state_d = pair.to(device), tuple(t.to(device) for t in state)

    def torch_step():
        with torch.no_grad():
            on_device.step(pair_d, state_d)
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    with tempfile.TemporaryDirectory() as tmp:
        path = export_step(model, Path(tmp) / "step.onnx", (h, w))
        sess = onnx_session(path, threads=args.threads)
        feeds = {"pair": pair.numpy(), "h": state[0].numpy(), "c": state[1].numpy()}
        ort_out = sess.run(None, feeds)
        with torch.no_grad():
            ref = model.step(pair, state)
        err = max(float(np.abs(ort_out[0] - ref[0].numpy()).max()),
                  float(np.abs(ort_out[1] - ref[1][0].numpy()).max()))
        t_torch, p90_torch = _time(torch_step, args.repeats)
        t_ort, p90_ort = _time(lambda: sess.run(None, feeds), args.repeats)
    ratio = t_torch / t_ort
    rows = {"config": args.config, "arch": args.arch, "input": f"{h}x{w}", "batch": args.batch, "threads": args.threads,
            "torch_device": str(device),
            "torch_eager_ms": round(t_torch, 2), "torch_eager_p90_ms": round(p90_torch, 2),
            "onnxruntime_ms": round(t_ort, 2), "onnxruntime_p90_ms": round(p90_ort, 2),
            "speedup": round(ratio, 2), "target_speedup": 1.8, "max_abs_difference": err,
            "torch": torch.__version__, "machine": machine_info()}
    print(f"{args.arch}/{args.config} at {h}x{w}, {args.threads} threads, one step (pair, h, c) -> (xi, h, c) "
          f"of {args.batch} pair(s)")
    print(f"  torch eager   {t_torch:8.1f} ms  (p90 {p90_torch:.1f})")
    print(f"  onnxruntime   {t_ort:8.1f} ms  (p90 {p90_ort:.1f})")
    print(f"  speed-up      {ratio:8.2f} x   (target >= 1.8x)   max |difference| {err:.2e}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    from avo_xai.errors import AvoXaiError

    try:
        main()
    except AvoXaiError as err:  # e.g. --device cuda on a machine without CUDA
        sys.exit(f"{Path(__file__).name}: error: {err}")
