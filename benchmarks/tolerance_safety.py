"""How far ``--tolerance`` can be trusted: the nested rule's error estimate against the true
error of IG, on random small ReLU networks whose IG is known exactly, and the smallest safety
factor (``--tolerance-safety F``) that makes the estimate a bound in every measured case, per
baseline.

    python benchmarks/tolerance_safety.py [--nets 150] [--json FILE] [--md FILE]

A ReLU network is piecewise linear, so along the straight IG path its input gradient is piecewise
constant: the exact IG is the sum over the path's pieces of (piece length) x (gradient there),
the pieces found layer by layer where a unit's pre-activation (affine in the path position on a
piece) changes sign. The reference is computed so, in float64.

Each network (fully connected or convolutional, 1-3 hidden layers of random width, He-scaled
weights, random biases so that units switch along the path) explains the tz output of a real
KITTI 06 pair (tests/data/kitti_mini) at 12 x 36, from the black or the blur baseline. The
engine (``SequenceExplainer`` on the generic path, float32) computes the nested rule's levels
4, 12, ... 2916 points, each with its own error estimate; for every tolerance T and factor F the
level ``--tolerance T --tolerance-safety F`` stops at is the first with F x estimate <= T (as the
engine's loop), and its true error is read off. A few (T, F) are also run through the engine's
own tolerance loop, which must stop at the same level.

Writes benchmarks/results/tolerance_safety.json and .md (or --json / --md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
KITTI_MINI = REPO / "tests" / "data" / "kitti_mini"
SIZE = (12, 36)
LEVELS = 7  # 4 * 3**6 = 2916 points at the top
TOLERANCES = (0.05, 0.02, 0.01, 0.005, 0.002)
FACTORS = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
SEARCH = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0)
BASELINES = ("black", "blur")
BATCH = 128  # IG points a batch: the networks are small


class ReluNet(torch.nn.Module):
    """A random ReLU network of the pair (6, H, W) -> tz; the other five outputs are 0."""

    input_size = SIZE
    context = "none"

    def __init__(self, seed: int) -> None:
        super().__init__()
        g = np.random.default_rng(seed)
        torch.manual_seed(seed)
        depth = int(g.integers(1, 4))
        self.kind = "conv" if g.random() < 0.5 else "mlp"
        layers: list[torch.nn.Module] = []
        if self.kind == "conv":
            channels, c = 6, 0
            for _ in range(depth):
                c = int(g.choice([4, 8, 16]))
                layers += [torch.nn.Conv2d(channels, c, 3, stride=2, padding=1), torch.nn.ReLU()]
                channels = c
            layers += [torch.nn.Flatten()]
            with torch.no_grad():
                width = int(torch.nn.Sequential(*layers)(torch.zeros(1, 6, *SIZE)).shape[1])
        else:
            layers, width = [torch.nn.Flatten()], 6 * SIZE[0] * SIZE[1]
            for _ in range(depth):
                w = int(g.choice([16, 32, 64]))
                layers += [torch.nn.Linear(width, w), torch.nn.ReLU()]
                width = w
        layers.append(torch.nn.Linear(width, 1))
        self.net = torch.nn.Sequential(*layers)
        with torch.no_grad():
            for m in self.net:
                if isinstance(m, (torch.nn.Linear, torch.nn.Conv2d)):
                    fan_in = m.weight[0].numel()
                    m.weight.normal_(0.0, float(np.sqrt(2.0 / fan_in)))
                    m.bias.normal_(0.0, float(g.uniform(0.1, 1.0)))
        self.label = f"{self.kind}, {depth} hidden"

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        return images - 0.5

    def step(self, pair, state):
        tz = self.net(pair)[:, 0]
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), None


def exact_ig(net: ReluNet, x: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """The exact IG (6, H, W) of ``net`` from ``b`` to ``x`` (network input space), float64."""
    seq = [m for m in net.net]
    d = x - b

    def forward_masked(alpha: torch.Tensor, masks: list[torch.Tensor]) -> list[torch.Tensor]:
        """Pre-activations of every ReLU with the ReLUs replaced by the given fixed masks."""
        h = b + alpha.view(-1, 1, 1, 1) * d
        pre, k = [], 0
        for m in seq:
            if isinstance(m, torch.nn.ReLU):
                pre.append(h)
                h = h * masks[k] if k < len(masks) else torch.relu(h)
                k += 1
            else:
                h = m(h)
        return pre

    with torch.no_grad():
        cuts = np.array([0.0, 1.0])
        n_relu = sum(isinstance(m, torch.nn.ReLU) for m in seq)
        for layer in range(n_relu):
            lo, hi = cuts[:-1], cuts[1:]
            mid = torch.tensor(0.5 * (lo + hi), dtype=torch.float64)
            pres_mid = forward_masked(mid, [])
            masks = [(p > 0).double() for p in pres_mid[:layer]]
            a0 = forward_masked(torch.tensor(lo, dtype=torch.float64), masks)[layer].flatten(1)
            a1 = forward_masked(torch.tensor(hi, dtype=torch.float64), masks)[layer].flatten(1)
            new = [cuts]
            change = (a0 * a1) < 0
            rows, cols = torch.nonzero(change, as_tuple=True)
            if len(rows):
                t = (a0[rows, cols] / (a0[rows, cols] - a1[rows, cols])).numpy()
                new.append(lo[rows.numpy()] + t * (hi - lo)[rows.numpy()])
            cuts = np.unique(np.concatenate(new))
        lo, hi = cuts[:-1], cuts[1:]
    total = torch.zeros_like(x)
    for k in range(0, len(lo), 256):
        mid = torch.tensor(0.5 * (lo[k:k + 256] + hi[k:k + 256]), dtype=torch.float64)
        pts = (b + mid.view(-1, 1, 1, 1) * d).requires_grad_(True)
        (grad,) = torch.autograd.grad(net.net(pts).sum(), pts)
        w = torch.tensor(hi[k:k + 256] - lo[k:k + 256], dtype=torch.float64).view(-1, 1, 1, 1)
        total += (w * grad).sum(0, keepdim=True)
    return (d * total)[0].numpy()


def midpoint_ig(net: ReluNet, x: torch.Tensor, b: torch.Tensor, n: int) -> np.ndarray:
    """float64 midpoint IG with ``n`` points (a check of :func:`exact_ig`)."""
    d, total = x - b, torch.zeros_like(x)
    for k in range(0, n, 512):
        a = (torch.arange(k, min(n, k + 512), dtype=torch.float64) + 0.5) / n
        pts = (b + a.view(-1, 1, 1, 1) * d).requires_grad_(True)
        (grad,) = torch.autograd.grad(net.net(pts).sum(), pts)
        total += grad.sum(0, keepdim=True)
    return (d * total / n)[0].numpy()


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a, np.float64) - b) / np.linalg.norm(b))


def case(seed: int, images: torch.Tensor, baseline: str) -> dict:
    """One network, pair and baseline: every level's true error and estimate."""
    from avo_xai.attribution.baselines import resolve_baseline
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
    from avo_xai.attribution.quadrature import NestedMidpoint
    from avo_xai.models.protocol import ModelCard, as_vo_model

    net = ReluNet(seed)
    k = seed % (len(images) - 1)
    prev, cur = images[k:k + 1], images[k + 1:k + 2]
    base = resolve_baseline(baseline)
    bp, bc = base(prev, 2 * k), base(cur, 2 * k + 1)
    x = torch.cat([prev, cur], 1).double() - 0.5
    b = torch.cat([bp, bc], 1).double() - 0.5
    exact = exact_ig(net.double(), x, b)
    net.float()
    model = as_vo_model(net, "relu")
    card = ModelCard(kind="bench", arch="relu", path=None, sha256=None, input_size=SIZE)
    rule = NestedMidpoint()
    levels = []
    for level in range(1, LEVELS):
        settings = AttributionSettings(target="tz", baseline=baseline, steps=rule.level_size(level), rule="nested",
                                       internal_batch=BATCH)
        fa = SequenceExplainer(model, card, settings, name="relu").attribute_frame(prev, cur, None, 1,
                                                                                 baselines=(bp, bc))
        got = np.concatenate([fa.prev, fa.cur])
        levels.append({"points": fa.steps, "estimate": fa.quadrature_error, "true": rel(got, exact)})
    return {"seed": seed, "net": net.label, "baseline": baseline, "pair": f"KITTI 06 {k}-{k + 1}", "levels": levels}


def stopped(levels: list[dict], tol: float, factor: float) -> dict:
    """The level the engine's tolerance loop stops at (the first with factor x estimate <= tol;
    the top one when none is)."""
    for lv in levels:
        if factor * lv["estimate"] <= tol:
            return lv
    return levels[-1]


def engine_stop(seed: int, images: torch.Tensor, baseline: str, tol: float, factor: float) -> int:
    """The points the engine's own tolerance loop stops at."""
    from avo_xai.attribution.baselines import resolve_baseline
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
    from avo_xai.attribution.quadrature import NestedMidpoint
    from avo_xai.models.protocol import ModelCard, as_vo_model

    net = ReluNet(seed)
    k = seed % (len(images) - 1)
    prev, cur = images[k:k + 1], images[k + 1:k + 2]
    base = resolve_baseline(baseline)
    bp, bc = base(prev, 2 * k), base(cur, 2 * k + 1)
    card = ModelCard(kind="bench", arch="relu", path=None, sha256=None, input_size=SIZE)
    settings = AttributionSettings(target="tz", baseline=baseline, tolerance=tol, tolerance_safety=factor,
                                   max_steps=NestedMidpoint().level_size(LEVELS - 1), internal_batch=BATCH)
    fa = SequenceExplainer(as_vo_model(net, "relu"), card, settings, name="relu").attribute_frame(
        prev, cur, None, 1, baselines=(bp, bc))
    return fa.steps


def summarise(cases: list[dict]) -> dict:
    """The ratio of true error to estimate over every level, and per tolerance and factor the
    cases whose tolerance was met with a true error above it; the smallest factor of
    :data:`SEARCH` with none."""
    ratios = [lv["true"] / lv["estimate"] for c in cases for lv in c["levels"] if lv["estimate"] > 0]
    table = {}

    def violations(f: float) -> list[dict]:
        out = []
        for tol in TOLERANCES:
            runs = [stopped(c["levels"], tol, f) for c in cases]
            reached = [r for r in runs if f * r["estimate"] <= tol]
            out.append({"tolerance": tol, "factor": f, "cases": len(reached),
                        "true_above_tolerance": sum(r["true"] > tol for r in reached),
                        "worst_true_over_tolerance": max((r["true"] / tol for r in reached), default=float("nan")),
                        "mean_points": float(np.mean([r["points"] for r in reached])) if reached else float("nan")})
        return out

    for f in FACTORS:
        for v in violations(f):
            table[f"{v['tolerance']:g}|{f:g}"] = v
    bound = next((f for f in SEARCH if all(v["true_above_tolerance"] == 0 for v in violations(f))), None)
    return {"cases": len(cases),
            "true_over_estimate": {"levels": len(ratios), "above_1": int(sum(r > 1 for r in ratios)),
                                   "max": max(ratios), "p95": float(np.percentile(ratios, 95)),
                                   "median": float(np.median(ratios))},
            "by_tolerance_and_factor": table, "smallest_bounding_factor": bound}


def markdown(result: dict) -> str:
    lines = ["# `--tolerance` and `--tolerance-safety` (`benchmarks/tolerance_safety.py`)", "",
             f"{result['nets']} random small ReLU networks (fully connected and convolutional, 1-3 hidden layers) "
             f"on real KITTI 06 pairs at {SIZE[0]}x{SIZE[1]}, each from the {' and the '.join(BASELINES)} baseline: "
             f"{len(result['cases'])} cases, exact float64 IG as the reference, the engine in float32 (torch "
             f"{result['torch']}, {result['seconds']:.0f} s; the exact IG is {result['exact_vs_midpoint_50000']:.1e} "
             "from a float64 midpoint sum of 50000 points, whose error falls as 1/n).", ""]
    for baseline, s in result["summary"].items():
        r = s["true_over_estimate"]
        lines += [f"## From the {baseline} baseline ({s['cases']} cases)", "",
                  f"True error over the nested rule's estimate, levels 12-{4 * 3 ** (LEVELS - 1)} points of every "
                  f"case: above 1 at {r['above_1']} of {r['levels']} levels ({100 * r['above_1'] / r['levels']:.0f} "
                  f"%), median {r['median']:.2f}, 95th percentile {r['p95']:.2f}, max {r['max']:.2f}.", "",
                  "Cases where the tolerance was met (F x estimate <= T) with a true error above T (worst true "
                  "error, mean points spent):", "",
                  "| T | " + " | ".join(f"F = {f:g}" for f in FACTORS) + " |", "|---|" + "---|" * len(FACTORS)]
        for tol in TOLERANCES:
            cells = []
            for f in FACTORS:
                v = s["by_tolerance_and_factor"][f"{tol:g}|{f:g}"]
                cells.append(f"{v['true_above_tolerance']} / {v['cases']} ({v['worst_true_over_tolerance']:.2f} T, "
                             f"{v['mean_points']:.0f} pts)")
            lines.append(f"| {tol:g} | " + " | ".join(cells) + " |")
        lines += ["", f"Smallest factor of {', '.join(f'{f:g}' for f in SEARCH)} with no true error above T in any "
                      f"case: {s['smallest_bounding_factor']}.", ""]
    lines += [f"The engine's own tolerance loop stopped at the simulated level in {result['engine_checks']['agree']} "
              f"of {result['engine_checks']['runs']} runs checked.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nets", type=int, default=150)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the networks are small)")
    ap.add_argument("--json", default=str(REPO / "benchmarks" / "results" / "tolerance_safety.json"))
    ap.add_argument("--md", default=str(REPO / "benchmarks" / "results" / "tolerance_safety.md"))
    args = ap.parse_args(argv)
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack

    t0 = time.perf_counter()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    stack = FrameStack.load(KittiOdometry(KITTI_MINI).sequence("06"), range(16), SIZE, progress=False)
    images = stack.images(0, 16)
    # the exact reference against a float64 midpoint sum of 50000 points (its error falls as 1/n), once
    net = ReluNet(0).double()
    x, b = torch.cat([images[0:1], images[1:2]], 1).double() - 0.5, torch.full((1, 6, *SIZE), -0.5, dtype=torch.float64)
    check = rel(midpoint_ig(net, x, b, 50000), exact_ig(net, x, b))
    cases = []
    for seed in range(args.nets):
        for baseline in BASELINES:
            cases.append(case(seed, images, baseline))
        print(f"[{time.perf_counter() - t0:5.0f} s] net {seed}: {cases[-1]['net']}", file=sys.stderr, flush=True)
    checks = [(c, tol, f) for c in cases[::7] for tol, f in ((0.01, 1.0), (0.01, 3.0), (0.002, 2.0))]
    agree = sum(engine_stop(c["seed"], images, c["baseline"], tol, f) == stopped(c["levels"], tol, f)["points"]
                for c, tol, f in checks)
    result = {"nets": args.nets, "size": list(SIZE), "tolerances": TOLERANCES, "factors": FACTORS,
              "exact_vs_midpoint_50000": check, "cases": cases,
              "engine_checks": {"runs": len(checks), "agree": int(agree)}, "torch": torch.__version__,
              "seconds": time.perf_counter() - t0}
    result["summary"] = {baseline: summarise([c for c in cases if c["baseline"] == baseline]) for baseline in BASELINES}
    text = markdown(result)
    print(text)
    for path, body in ((args.json, json.dumps(result, indent=1) + "\n"), (args.md, text)):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_text(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
