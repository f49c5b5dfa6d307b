"""Integrated gradients per frame: the avo-xai engine against captum used naively, against a
float64 IG and against the fp32 compute bound, measured side by side in one run.

    python benchmarks/ig_bench.py [--model random|avo|deepvo|CKPT] [--config paper] [--size 192x640]
                                  [--steps 50] [--device cpu] [--quick]

- naive: captum IntegratedGradients on the model as it comes (weights requiring grad,
  internal_batch_size=1, fp32 eager, contiguous layout);
- engine: avo_xai.attribution.SequenceExplainer (a frozen copy with BatchNorm folded, channels_last, the
  path integrated after the affine first convolution, LSTM cells, a few steps a batch);
- matched: naive's layout and order of operations (contiguous, BatchNorm unfused, path in input
  space), only frozen and batched: how close float32 gets when nothing but the batching changes;
- float64: the same as matched on a float64 copy of the model, with the same steps and rule
  (Gauss-Legendre): the agreement reference. At 8x the steps it is the converged reference;
- bound: FLOPs of one forward pass plus input gradient (torch's FlopCounterMode) x steps,
  divided by the measured float32 matmul rate.

Agreement target: the engine within 1.5e-3 relative L2 of the float64 IG of the same steps and
rule, and within 1.5x naive float32 captum's own distance to it where the engine's distance is
above 1e-4 (below it both are float32 rounding, as at the toy size of gpu_check.sh --dry-run and
on the small models, and the ratio is not judged). The run prints PASS or FAIL and exits non-zero
on FAIL. It also reports the quadrature error at --steps (against float64 at 8x
the steps) and, for each integration rule captum offers, the fewest steps whose float32 result
(captum on the engine's explained function) is within 1 % of the converged reference, with the
engine-equivalent seconds per frame there.

Timings are interleaved in one process (naive, engine, matched, matmul rate, repeated; the best
of each counts), because this machine's speed drifts by tens of percent within minutes. Peak
memory is measured in separate processes; the cost of 2N frames against N includes the context
pass. --quick runs the shipped small AVO on real KITTI 06 frames (tests/data/kitti_mini) in
about a minute on two cores and writes nothing unless --json or --md is given.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
KITTI_MINI = REPO / "tests" / "data" / "kitti_mini"
RULES = ("riemann_left", "riemann_right", "riemann_middle", "riemann_trapezoid", "gausslegendre")
ENGINE_RULE = "gausslegendre"  # SequenceExplainer always integrates with it
AGREEMENT_MAX = 1.5e-3  # engine vs float64 IG of the same steps and rule, relative L2
AGREEMENT_RATIO = 1.5  # ... and at most this times naive float32 captum's distance to it,
AGREEMENT_FLOOR = 1e-4  # ... judged only where the engine's distance is above this: below it both
# distances are float32 rounding (small networks, toy sizes), and their ratio shows nothing
REFERENCE_FACTOR = 8  # the converged reference: float64 Gauss-Legendre at this many times --steps
RULE_TOLERANCE = 0.01  # relative L2 to the converged reference a rule's step count must reach


# -- the problem every method attributes ---------------------------------------------------------
@dataclass
class Problem:
    """One model (a fresh copy per method: methods change dtype and requires_grad), one pair of
    frames (1, 3, H, W) each in network input space, the recurrent state before it, and a
    frame stack from sequence frame 0 for the linearity check."""

    label: str
    size: tuple[int, int]
    make_model: Callable
    prev: torch.Tensor
    cur: torch.Tensor
    state: tuple[torch.Tensor, torch.Tensor]
    stack_for: Callable  # n_frames -> FrameStack of sequence frames 0..n_frames-1
    notes: dict = field(default_factory=dict)


def build(config: str, arch: str, size, device: str):
    """A VONet of ``config`` with random weights (seed 0), BatchNorm statistics of random input and
    attention switched on, and a checkpoint record of it."""
    from avo_xai.models import CONFIGS, VONet
    from avo_xai.models.vonet.checkpoint import Checkpoint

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


def builtin_sequence():
    """Built-in sequence 07 (rendered on first use), or None where it cannot be had."""
    try:
        from avo_xai.data.builtin import builtin_dir
        from avo_xai.data.kitti import KittiOdometry

        return KittiOdometry(builtin_dir()).sequence("07")
    except Exception:
        return None


def frames(n: int, size, seed: int = 0) -> torch.Tensor:
    """n+1 consecutive frames (1, 3, H, W) each: built-in sequence 07 from frame 100 if it can be
    had, else noise."""
    from avo_xai.data.frames import resize_rgb

    seq = builtin_sequence()
    if seq is not None:  # network input of avo-xai's own models: RGB in [0, 1] minus 0.5
        return torch.stack([torch.from_numpy(resize_rgb(seq.load_rgb(100 + k), size).transpose(2, 0, 1)
                                             .astype(np.float32) / 255.0 - 0.5) for k in range(n + 1)])
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n + 1, 3, *size, generator=g) - 0.5


def noise_stack(n_frames: int, size):
    """A FrameStack of noise frames under a stand-in sequence (when no data can be had)."""
    from avo_xai.inference.frames import FrameStack

    f = frames(n_frames - 1, size)
    return FrameStack(sequence=type("S", (), {"seq": "bench"})(), frames=range(n_frames), size=size,
                      data=((f + 0.5) * 255).round().clamp(0, 255).to(torch.uint8).numpy())


def make_problem(args) -> Problem:
    """The model, pair and state of this run.

    ``--model random``: a VONet of --config/--arch with random weights on built-in frames 100 and
    101 of sequence 07, from the zero state (the README's paper AVO row). A zoo name or checkpoint
    path: that trained model on real KITTI 06 frames (tests/data/kitti_mini) ending at --frame,
    from its own recurrent state after the frames before."""
    from avo_xai.errors import AvoXaiError
    from avo_xai.inference.frames import FrameStack

    if args.model == "random":
        size = tuple(args.size_hw or (192, 640))

        def make_model():
            return build(args.config, args.arch, size, args.device)

        f = frames(1, size)
        prev, cur = f[0:1].to(args.device), f[1:2].to(args.device)
        model, ckpt = make_model()
        seq = builtin_sequence()

        def stack_for(n):
            return noise_stack(n, size) if seq is None else FrameStack.load(seq, range(n), size, progress=False)

        return Problem(label=f"{args.arch}/{args.config} (random weights)", size=size, make_model=make_model,
                       prev=prev, cur=cur, state=model.zero_state(1, prev), stack_for=stack_for,
                       notes={"frames": "built-in 07, 100-101" if seq is not None else "noise", "state": "zero"})
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.recurrent import run_context
    from avo_xai.models.vonet import zoo

    path = zoo.resolve(args.model)

    def make_model():
        model, ckpt = zoo.load(str(path))
        return model.to(args.device), ckpt

    model, ckpt = make_model()
    size = tuple(ckpt.input_size)
    if args.size_hw and tuple(args.size_hw) != size:
        raise AvoXaiError(f"{args.model} runs at {size[0]}x{size[1]}, not {args.size}; drop --size or use "
                          "--model random")
    if not KITTI_MINI.is_dir():
        raise AvoXaiError(f"real frames not found at {KITTI_MINI}; run from a clone of the repository")
    seq = KittiOdometry(KITTI_MINI).sequence("06")
    if not 1 <= args.frame < len(seq):
        raise AvoXaiError(f"--frame {args.frame} is outside 1..{len(seq) - 1} (KITTI 06 in tests/data has "
                          f"{len(seq)} frames); pick one inside")
    if 2 * args.frames + 2 > len(seq):
        raise AvoXaiError(f"--frames {args.frames} needs {2 * args.frames + 2} frames and KITTI 06 in tests/data "
                          f"has {len(seq)}; lower --frames")
    stack = FrameStack.load(seq, range(args.frame + 1), size, progress=False)
    state = tuple(s.to(args.device) for s in run_context(model, stack).state_before(args.frame))
    pair = stack.model_pairs(model, args.frame, args.frame + 1).to(args.device)

    def stack_for(n):
        return FrameStack.load(seq, range(n), size, progress=False)

    return Problem(label=f"{ckpt.arch}/{ckpt.config.name} ({path.name})", size=size, make_model=make_model,
                   prev=pair[:, :3].contiguous(), cur=pair[:, 3:].contiguous(), state=state, stack_for=stack_for,
                   notes={"frames": f"KITTI 06, {args.frame - 1}-{args.frame}", "state": "context"})


# -- the methods ---------------------------------------------------------------------------------
def naive_attribution(model, prev, cur, state, target, baseline_prev, baseline_cur, steps: int,
                      internal_batch: int = 1):
    """captum used the plain way (weights requiring grad, batch of one step, no layout tuning) with
    the engine's rule; the same in float64 with a larger batch is the benchmark's reference."""
    def forward(p, c_, h, c):
        xi, _ = model.step(torch.cat([p, c_], dim=1), (h, c))
        return target(xi)

    from captum.attr import IntegratedGradients

    ig = IntegratedGradients(forward)
    return ig.attribute((prev, cur), baselines=(baseline_prev, baseline_cur), additional_forward_args=state,
                        n_steps=steps, method=ENGINE_RULE, internal_batch_size=internal_batch,
                        return_convergence_delta=True)


def run_naive(model, prev, cur, state, steps):
    from avo_xai.attribution.targets import make_target

    (a_prev, a_cur), _ = naive_attribution(model, prev, cur, state, make_target("tz"),
                                           torch.full_like(prev, -0.5), torch.full_like(cur, -0.5), steps)
    return torch.cat([a_prev, a_cur], 1)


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
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer

    eng = SequenceExplainer(model, ckpt, AttributionSettings(target="tz", baseline="black", steps=steps))

    def run_engine():
        fa = eng.attribute_frame(prev + 0.5, cur + 0.5, state, 1)  # the engine takes images in [0, 1]
        return torch.cat([torch.from_numpy(fa.prev), torch.from_numpy(fa.cur)])[None]
    run_engine.engine = eng
    return run_engine


def float64_ig(problem: Problem, steps: int) -> np.ndarray:
    """Gauss-Legendre IG of the pair on a float64 copy of the model (captum, input space)."""
    model, ckpt = problem.make_model()
    return method_runner("fp64", model, ckpt, problem.prev, problem.cur, problem.state, steps)().cpu().numpy()


def engine_rule_ig(eng, prev, cur, state, steps: int, rule: str) -> np.ndarray:
    """IG of the pair with integration rule ``rule``: captum on the engine's explained function
    (the frozen step, path after the stem, float32), pulled back to the pixels as the engine does.
    With Gauss-Legendre this is the engine's own computation."""
    from captum.attr import IntegratedGradients

    from avo_xai.attribution._heap import retained_heap

    pair = torch.cat([prev, cur], dim=1)
    base = torch.cat([eng.baseline(prev, 0), eng.baseline(cur, 1)], dim=1)
    z_x, z_b = eng.step.stem_output(pair), eng.step.stem_output(base)
    ig = IntegratedGradients(eng._forward, multiply_by_inputs=False)
    with retained_heap():
        grad_z = ig.attribute(z_x, baselines=z_b, additional_forward_args=(state[0], state[1], None),
                              n_steps=steps, method=rule, internal_batch_size=min(steps, eng.auto_batch))
        return ((pair - base) * eng.step.stem_input_gradient(grad_z, pair.shape)).detach().cpu().numpy()


# -- measures ------------------------------------------------------------------------------------
def rel_l2(a, b) -> float:
    """||a - b|| / ||b|| over all pixels and channels (b the reference)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@dataclass(frozen=True)
class Agreement:
    """Relative L2 of the engine and of naive float32 captum to the float64 IG of the same steps
    and rule, and the verdict on the two agreement targets."""

    engine: float
    naive: float

    @property
    def within_max(self) -> bool:
        return self.engine <= AGREEMENT_MAX

    @property
    def ratio_judged(self) -> bool:
        """Whether the distances are large enough for their ratio to say anything (above the
        float32 floor); below it the absolute target alone is judged."""
        return self.engine > AGREEMENT_FLOOR

    @property
    def within_ratio(self) -> bool:
        return not self.ratio_judged or self.engine <= AGREEMENT_RATIO * self.naive

    @property
    def passed(self) -> bool:
        return self.within_max and self.within_ratio


@dataclass
class StepSearch:
    """The fewest steps found whose error is within tolerance (None: not within max_steps), and
    every step count evaluated with its error."""

    steps: int | None
    errors: dict[int, float]
    seconds: dict[int, float]


def steps_to_tolerance(error: Callable[[int], tuple[float, float]], tolerance: float, start: int = 2,
                       max_steps: int = 4096) -> StepSearch:
    """Fewest steps n with error(n)[0] <= tolerance: doubling from ``start`` until it holds, then
    bisection between the last count that missed and the first that met it. A quadrature error
    falls with n, but not strictly (Gauss-Legendre's wiggles), so the result is the smallest
    count on this grid, not a proof that no smaller one passes; counts below ``start`` are not
    tried (captum's Riemann rules need two). ``error`` returns (error, seconds)."""
    errors, seconds = {}, {}

    def passes(n: int) -> bool:
        if n not in errors:
            errors[n], seconds[n] = error(n)
        return errors[n] <= tolerance

    start = max(1, start)
    lo, n = start - 1, start
    while not passes(n):
        if n >= max_steps:
            return StepSearch(None, errors, seconds)
        lo, n = n, min(2 * n, max_steps)
    hi = n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if passes(mid):
            hi = mid
        else:
            lo = mid
    return StepSearch(hi, errors, seconds)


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


def child(args) -> None:
    """Measure one method in a fresh process (peak memory is per process)."""
    torch.set_num_threads(args.threads)
    problem = make_problem(args)
    model, ckpt = problem.make_model()
    method_runner(args.child, model, ckpt, problem.prev, problem.cur, problem.state, args.steps)()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    if args.device == "cuda":
        peak = torch.cuda.max_memory_allocated()
    Path(args.out).write_text(json.dumps({"peak_bytes": peak}))


def peak_memory(args, method: str, folder: Path) -> float:
    """Peak bytes of one attribution by ``method`` in a fresh process."""
    out = folder / f"{method}.json"
    cmd = [sys.executable, __file__, "--child", method, "--out", str(out), "--model", args.model, "--config",
           args.config, "--arch", args.arch, "--steps", str(args.steps), "--device", args.device, "--threads",
           str(args.threads), "--frame", str(args.frame)] + (["--size", args.size] if args.size else [])
    subprocess.run(cmd, check=True)
    return json.loads(out.read_text())["peak_bytes"]


def linearity(args, problem: Problem) -> dict:
    """Engine time for N and 2N frames of a sequence, context pass included."""
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer

    model, ckpt = problem.make_model()
    eng = SequenceExplainer(model, ckpt, AttributionSettings(target="tz", steps=args.steps))
    stack = problem.stack_for(2 * args.frames + 2)
    eng.explain(stack, range(1, 2), progress=False)  # warm-up
    out = {args.frames: float("inf"), 2 * args.frames: float("inf")}
    for _ in range(max(1, args.repeats)):  # interleaved, as the method timings
        for n in out:
            secs, _ = best_of(1, lambda n=n: eng.explain(stack, range(1, 1 + n), progress=False))
            out[n] = min(out[n], secs)
    return out


def rule_searches(eng, problem: Problem, reference: np.ndarray, steps: int, max_steps: int,
                  rules=RULES) -> dict:
    """Per integration rule: error at ``steps``, and the fewest steps within RULE_TOLERANCE of
    ``reference`` (float32 captum on the engine's explained function), and the sum of the rule's
    weights at ``steps`` (captum's own; a rule whose weights do not sum to one is off by that
    factor however smooth the integrand)."""
    from captum.attr._utils.approximation_methods import approximation_parameters

    out = {}
    for rule in rules:
        def error(n, rule=rule):
            t = time.perf_counter()
            a = engine_rule_ig(eng, problem.prev, problem.cur, problem.state, n, rule)
            return rel_l2(a, reference), time.perf_counter() - t

        at_steps, _ = error(steps)
        search = steps_to_tolerance(error, RULE_TOLERANCE, max_steps=max_steps)
        weight_sum = float(sum(approximation_parameters(rule)[0](steps)))
        out[rule] = {"error_at_steps": at_steps, "weight_sum_at_steps": weight_sum,
                     "steps_to_tolerance": search.steps,
                     "error_at_found": None if search.steps is None else search.errors[search.steps],
                     "measured_once_s": None if search.steps is None else search.seconds[search.steps],
                     "errors": {str(k): v for k, v in sorted(search.errors.items())}}
    return out


# -- report --------------------------------------------------------------------------------------
def report_lines(r: dict) -> list[str]:
    """The printed report of a result dict (also the body of the markdown file)."""
    ag, q = r["agreement"], r["quadrature"]
    lines = [f"IG of {r['model']} at {r['size']}, {r['steps']} steps, {r['device']}, {r['threads']} threads "
             f"({r['frames']}, {r['state']} state, target tz, black baseline)",
             f"{'method':34s} {'s/frame':>9s} {'peak GiB':>9s}"]
    for name, s, m in (("naive captum (batch 1, eager)", r["naive_s_per_frame"], r["peak_gib"]["naive"]),
                       ("avo-xai engine", r["engine_s_per_frame"], r["peak_gib"]["engine"]),
                       ("fp32 compute bound", r["compute_bound_s_per_frame"], float("nan")),
                       ("naive's layout, frozen, batch 5", r["matched_layout"]["s_per_frame"], float("nan"))):
        lines.append(f"{name:34s} {s:9.2f} {m:9.2f}")
    lines += [
        f"engine speed-up over naive: {r['speedup']:.2f}x (target >= 2; repeat by repeat "
        f"{', '.join(f'{x:.2f}x' for x in r['speedup_by_repeat'])})",
        f"engine at {100 * r['fraction_of_bound']:.0f}% of the compute bound (target >= 70%, aim 90%)",
        f"relative L2 engine vs naive: {r['relative_l2']:.2e}; naive's layout (frozen, batch 5) vs naive: "
        f"{r['matched_layout']['relative_l2_to_naive']:.2e}, "
        f"{r['naive_s_per_frame'] / r['matched_layout']['s_per_frame']:.2f}x faster than naive",
        f"relative L2 to float64 IG ({r['steps']} steps, {ENGINE_RULE}): engine {ag['engine']:.2e}, naive "
        f"{ag['naive']:.2e}, naive's layout {ag['matched']:.2e}",
        f"  engine <= {AGREEMENT_MAX:.1e}: {'PASS' if ag['within_max'] else 'FAIL'}; "
        f"engine <= {AGREEMENT_RATIO}x naive "
        f"({AGREEMENT_RATIO * ag['naive']:.2e}): "
        + (f"{'PASS' if ag['within_ratio'] else 'FAIL'}" if ag.get("ratio_judged", True) else
           f"not judged (engine below the float32 floor {ag.get('floor', AGREEMENT_FLOOR):.0e})")
        + f" (engine / naive {ag['engine'] / ag['naive']:.2f})",
        f"quadrature error at {r['steps']} steps against float64 at {q['reference_steps']} ({ENGINE_RULE}): "
        f"float64 {q['float64']:.2e}, engine {q['engine']:.2e}, naive {q['naive']:.2e}; float32 noise / "
        f"quadrature error {ag['engine'] / q['float64']:.2f} (engine)",
        f"  the reference's own convergence: float64 at {q['check_steps']} vs {q['reference_steps']} steps "
        f"{q['reference_check']:.2e}",
        f"steps to {100 * RULE_TOLERANCE:g}% relative L2 of float64 at {q['reference_steps']} steps (float32 captum on "
        f"the engine's function; s/frame = the engine's best per-step time at {r['steps']} steps x steps; "
        "measured: that search run, once)",
        f"  {'rule':18s} {'err@' + str(r['steps']):>9s} {'wsum@' + str(r['steps']):>8s} {'steps':>6s} {'err':>9s} "
        f"{'s/frame':>8s} {'measured':>9s}",
    ]
    per_step = r["engine_s_per_frame"] / r["steps"]
    for rule, x in r["rules"].items():
        n, head = x["steps_to_tolerance"], f"  {rule:18s} {x['error_at_steps']:9.2e} {x['weight_sum_at_steps']:8.4f}"
        if n is None:
            lines.append(f"{head} {'>' + str(r['rules_max_steps']):>6s}")
        else:
            lines.append(f"{head} {n:6d} {x['error_at_found']:9.2e} {per_step * n:8.2f} {x['measured_once_s']:9.2f}")
    lin = r["linearity"]
    (n1, t1), (n2, t2) = sorted(((int(k), v) for k, v in lin.items()))
    lines += [
        f"{n2} frames vs {n1} frames incl. context: {t2:.1f} s / {t1:.1f} s = {r['linearity_ratio']:.2f}x "
        "(target <= 2.1)",
        f"engine internal batch {r['internal_batch']} steps, torch.compile {'on' if r['compiled'] else 'off'} "
        f"(cold compile and first frame {r['warmup_s']:.1f} s); forward+input-gradient {r['gflop_per_step']:.2f} "
        f"GFLOP per step, matmul {r['matmul_gflops']:.0f} GFLOP/s; total {r['total_s']:.0f} s",
        f"agreement: {'PASS' if ag['passed'] else 'FAIL'}",
    ]
    return lines


def markdown(r: dict) -> str:
    return ("# IG benchmark (`benchmarks/ig_bench.py`)\n\nLast run, figures as printed "
            f"(torch {r['torch']}; JSON beside this file):\n\n```\n" + "\n".join(report_lines(r)) + "\n```\n")


# -- main ----------------------------------------------------------------------------------------
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="IG engine benchmark")
    ap.add_argument("--model", default=None, help="random (a VONet of --config/--arch with random weights, the "
                    "default), or a zoo name (avo, deepvo) or checkpoint path: a trained model on KITTI 06 frames")
    ap.add_argument("--config", default="paper")
    ap.add_argument("--arch", default="avo")
    ap.add_argument("--size", default=None, help="HxW; default 192x640 for --model random, else the model's own")
    ap.add_argument("--frame", type=int, default=8, help="KITTI 06 frame whose pair a trained model explains")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--frames", type=int, default=2, help="N of the linearity check (N and 2N frames)")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs of each measurement (the best counts); "
                    "default 2, 1 with --quick")
    ap.add_argument("--rules-max-steps", type=int, default=4096, help="give up a rule's step search here")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--quick", action="store_true", help="the shipped small AVO (unless --model) and one repeat: "
                    "about a minute on two cores; writes nothing unless --json or --md")
    ap.add_argument("--json", default=None, help="default benchmarks/results/ig_bench.json (none with --quick)")
    ap.add_argument("--md", default=None, help="default benchmarks/results/ig_bench.md (none with --quick)")
    ap.add_argument("--accuracy", action="store_true", help="instead: the evaluations each rule needs for 1 %% and "
                    "0.5 %% of float64 IG and what --tolerance 0.01 spends (benchmarks/ig_accuracy.py; its options)")
    ap.add_argument("--child", choices=["naive", "engine"], help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.model = args.model or ("avo" if args.quick else "random")
    args.repeats = args.repeats or (1 if args.quick else 2)
    if not args.quick:
        args.json = args.json or str(REPO / "benchmarks" / "results" / "ig_bench.json")
        args.md = args.md or str(REPO / "benchmarks" / "results" / "ig_bench.md")
    args.size_hw = [int(v) for v in args.size.split("x")] if args.size else None
    return args


def stage(t_start: float, what: str) -> None:
    """One progress line on stderr (a full run takes tens of minutes)."""
    print(f"[ig_bench {time.perf_counter() - t_start:6.0f} s] {what}", file=sys.stderr, flush=True)


def main() -> int:
    if "--accuracy" in sys.argv[1:]:  # accuracy per evaluation: benchmarks/ig_accuracy.py with the other options
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import ig_accuracy

        return ig_accuracy.main([a for a in sys.argv[1:] if a != "--accuracy"])
    args = parse_args()
    if args.child:
        child(args)
        return 0
    t_start = time.perf_counter()
    torch.set_num_threads(args.threads)
    stage(t_start, "peak memory of naive and engine, one process each")
    with tempfile.TemporaryDirectory(prefix="ig_bench_") as tmp:  # peak memory: one fresh process each
        peaks = {method: peak_memory(args, method, Path(tmp)) for method in ("naive", "engine")}
    problem = make_problem(args)
    stage(t_start, f"timings, {args.repeats} interleaved repeats")
    runners = {}
    for method in ("naive", "engine", "matched"):
        model, ckpt = problem.make_model()
        runners[method] = method_runner(method, model, ckpt, problem.prev, problem.cur, problem.state, args.steps)
    t = time.perf_counter()
    runners["engine"]()  # warm-up
    warm = time.perf_counter() - t
    eng = runners["engine"].engine
    times = {"naive": [], "engine": [], "matched": []}
    rates, attrs = [], {}
    for _ in range(max(1, args.repeats)):  # interleaved: the machine's drift hits all alike
        for method, run in runners.items():
            secs, out = best_of(1, run)
            attrs[method] = out.detach().cpu().numpy()
            times[method].append(secs)
        rates.append(matmul_rate(args.device))
    model, _ = problem.make_model()
    flops = flops_per_step(model, problem.size, args.device)
    rate = max(rates)
    bound = flops * args.steps / rate
    naive_s, engine_s = min(times["naive"]), min(times["engine"])

    ref_steps = REFERENCE_FACTOR * args.steps
    stage(t_start, f"float64 IG at {args.steps}, {ref_steps} and {ref_steps // 2} steps")
    fp64 = float64_ig(problem, args.steps)  # agreement: same steps and rule, float64
    agreement = Agreement(engine=rel_l2(attrs["engine"], fp64), naive=rel_l2(attrs["naive"], fp64))
    reference = float64_ig(problem, ref_steps)  # the converged reference
    check = float64_ig(problem, ref_steps // 2)
    stage(t_start, f"steps to {100 * RULE_TOLERANCE:g}% for each rule")
    rules = rule_searches(eng, problem, reference, args.steps, args.rules_max_steps)
    stage(t_start, f"linearity, {args.frames} and {2 * args.frames} frames")
    lin = linearity(args, problem)
    n1, n2 = sorted(lin)
    gib = 2.0**30
    result = {
        "model": problem.label, "config": args.config if args.model == "random" else None, "arch": args.arch,
        "size": "x".join(map(str, problem.size)), "steps": args.steps, "device": args.device,
        "threads": args.threads, "quick": args.quick, **problem.notes,
        "naive_s_per_frame": naive_s, "engine_s_per_frame": engine_s, "compute_bound_s_per_frame": bound,
        "speedup": naive_s / engine_s, "speedup_by_repeat": [a / b for a, b in zip(times["naive"], times["engine"])],
        "fraction_of_bound": bound / engine_s, "relative_l2": rel_l2(attrs["engine"], attrs["naive"]),
        "agreement": {"engine": agreement.engine, "naive": agreement.naive, "matched": rel_l2(attrs["matched"], fp64),
                      "max": AGREEMENT_MAX, "ratio": AGREEMENT_RATIO, "floor": AGREEMENT_FLOOR,
                      "ratio_judged": agreement.ratio_judged, "within_max": agreement.within_max,
                      "within_ratio": agreement.within_ratio, "passed": agreement.passed},
        "quadrature": {"rule": ENGINE_RULE, "reference_steps": ref_steps, "check_steps": ref_steps // 2,
                       "float64": rel_l2(fp64, reference), "engine": rel_l2(attrs["engine"], reference),
                       "naive": rel_l2(attrs["naive"], reference), "reference_check": rel_l2(check, reference)},
        "rules": rules, "rules_tolerance": RULE_TOLERANCE, "rules_max_steps": args.rules_max_steps,
        "rules_seconds": "engine best per-step time at --steps x steps; measured_once_s: that search run",
        "matched_layout": {"s_per_frame": min(times["matched"]),
                           "relative_l2_to_naive": rel_l2(attrs["matched"], attrs["naive"])},
        "timings_s": times, "matmul_gflops_runs": [r / 1e9 for r in rates],
        "peak_gib": {"naive": peaks["naive"] / gib, "engine": peaks["engine"] / gib},
        "linearity": {str(k): v for k, v in lin.items()}, "linearity_ratio": lin[n2] / lin[n1],
        "gflop_per_step": flops / 1e9, "matmul_gflops": rate / 1e9, "internal_batch": int(eng.auto_batch),
        "compiled": bool(eng.compiled), "warmup_s": float(warm), "torch": torch.__version__,
    }
    result["total_s"] = time.perf_counter() - t_start
    print("\n".join(report_lines(result)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(markdown(result))
    return 0 if agreement.passed else 1


if __name__ == "__main__":
    from avo_xai.errors import AvoXaiError

    try:
        sys.exit(main())
    except AvoXaiError as err:  # e.g. --device cuda on a machine without CUDA
        sys.exit(f"{Path(__file__).name}: error: {err}")
