"""How far can point placement take IG on these networks? The integrand's variation along the
path, and the error of the midpoint rule under warps ``a = u**p``, against a float64 reference.

    python benchmarks/ig_placement.py [--models avo,deepvo] [--fine 256] [--json FILE]

For each model and frame of ``benchmarks/ig_accuracy.py --quick`` (KITTI 06 frames 20, 23, 40,
43 and built-in 07 frames 100, 105), it evaluates the integrand (x - b) * grad F(b + a (x - b))
on ``--fine`` midpoints in a, and from it:

- ``variation_by_eighth``: the summed change of the integrand between neighbouring points in
  each eighth of the path (relative to the norm of the reference IG);
- ``bound_ratio_warp``, ``bound_ratio_best``: the error the warp p = 1.5 (the nested rule's) and
  the best density for this very frame would leave, relative to uniform points, predicted from
  the local variation (for a random-walk-like integrand the n-point error^2 is about
  integral D(a) h(a)^2 da, D the local variance rate and h the local spacing, which the density
  D^(1/3) minimises);
- ``errors``: measured errors of the warped midpoint rule, p in 1, 1.5, 2, 3 and n in 8..32.

It prints one line a frame and writes JSON (default benchmarks/results/ig_placement.json).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ig_accuracy import Frame, frame_sets  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
POWERS = (1.0, 1.5, 2.0, 3.0)
POINTS = (8, 12, 16, 20, 24, 32)


def integrand(frame: Frame, a: np.ndarray) -> np.ndarray:
    """(len(a), D): the pulled-back integrand at each path position."""
    eng, rows = frame.engine, []
    fn = None if eng.fast else eng.function(frame.state, None, frame.reference_native)
    for x in a:
        total = eng._gradient_sum(frame.prev, frame.cur, frame.bp, frame.bc, fn, None, frame.state, np.array([x]),
                                  np.ones(1), 1, frame.z)
        rows.append(eng._pull_back(total, 1, frame.prev, frame.cur, frame.bp, frame.bc, frame.z).double().numpy().ravel())
    return np.stack(rows)


def warped_error(frame: Frame, p: float, n: int) -> float:
    eng = frame.engine
    fn = None if eng.fast else eng.function(frame.state, None, frame.reference_native)
    u = (np.arange(n) + 0.5) / n
    total = eng._gradient_sum(frame.prev, frame.cur, frame.bp, frame.bc, fn, None, frame.state, u ** p,
                              p * u ** (p - 1), eng.auto_batch, frame.z)
    attr = eng._pull_back(total, n, frame.prev, frame.cur, frame.bp, frame.bc, frame.z).double().numpy().ravel()
    return float(np.linalg.norm(attr - frame.exact.ravel()) / np.linalg.norm(frame.exact))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--models", default="avo,deepvo")
    ap.add_argument("--fine", type=int, default=256)
    ap.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "ig_placement.json"))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context
    from avo_xai.models.registry import load_model

    t0, rows = time.perf_counter(), []
    for spec in args.models.split(","):
        model, ckpt = load_model(spec)
        for label, root, seq_id, frames in frame_sets(True):
            seq = KittiOdometry(root).sequence(seq_id)
            stack = FrameStack.load(seq, range(0, max(frames) + 1), tuple(model.input_size), progress=False)
            context = run_context(model, stack)
            for t in frames:
                fr = Frame(spec, model, ckpt, stack, context, t)
                a = (np.arange(args.fine) + 0.5) / args.fine
                values = integrand(fr, a)
                norm = np.linalg.norm(fr.exact)
                step = np.linalg.norm(np.diff(values, axis=0), axis=1) / norm
                rate = step ** 2  # local variance rate of the integrand, per fine step
                mid = (np.arange(len(rate)) + 1.0) / args.fine
                warp = (2.0 / 3.0) * mid ** (-1.0 / 3.0)  # the density of a = u**1.5
                best = rate ** (1 / 3) / np.mean(rate ** (1 / 3))
                row = {"model": spec, "data": label, "frame": t,
                       "fine_rule_error": float(np.linalg.norm(values.mean(0) - fr.exact.ravel()) / norm),
                       "variation_by_eighth": [float(step[k * len(step) // 8:(k + 1) * len(step) // 8].sum())
                                               for k in range(8)],
                       "bound_ratio_warp": float(np.sqrt(np.mean(rate / warp ** 2) / np.mean(rate))),
                       "bound_ratio_best": float(np.sqrt(np.mean(rate / best ** 2) / np.mean(rate))),
                       "errors": {f"p{p:g}_n{n}": warped_error(fr, p, n) for p in POWERS for n in POINTS}}
                rows.append(row)
                e = row["errors"]
                print(f"{spec} {label} {t}: p=1.5 error n=16 {100 * e['p1.5_n16']:.2f} %, n=24 "
                      f"{100 * e['p1.5_n24']:.2f} %, n=32 {100 * e['p1.5_n32']:.2f} %; best density would leave "
                      f"{row['bound_ratio_best'] / row['bound_ratio_warp']:.2f}x the warp's error", flush=True)
    Path(args.json).write_text(json.dumps({
        "command": "python benchmarks/ig_placement.py " + " ".join(argv or sys.argv[1:]), "cores": os.cpu_count(),
        "seconds": round(time.perf_counter() - t0, 1), "fine_points": args.fine, "frames": rows}, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
