"""The attribution engine: one model's explanation of every frame of a range, on captum.

captum integrates (or perturbs); this module supplies the explained function of each frame
(:class:`~avo_xai.attribution.explained.ExplainedFunction`: the pair (t-1, t) with the
recurrent state before t held fixed), its inputs (both frames, images in [0, 1], attributed
separately), baselines in the same space, the cache and the tolerance loop.

A model that offers a frozen step (the ``frozen_step`` capability: avo-xai's own networks) is
integrated on it, faster and with the same results: BatchNorm folded, channels_last, the path
integrated after the affine first convolution, the LSTM cells without weight gradients. Every
other model, and every method but IG, goes through the explained function directly. Both use a
memory-bounded internal batch of IG steps, and freed memory stays in the process while they run
(``_heap``: no page faults on every step's activations).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from captum.attr import IntegratedGradients

from avo_xai._progress import tqdm
from avo_xai.attribution._heap import retained_heap
from avo_xai.attribution.baselines import (
    IMAGE_BASELINES,
    baseline_name,
    is_pair_baseline,
    parse_baseline,
    resolve_baseline,
)
from avo_xai.attribution.explained import (
    ExplainedFunction,
    check_frames,
    completeness_warning,
    divisor_at_most,
    memory_budget,
    step_bytes,
    steps_per_batch,
)
from avo_xai.attribution.placement import (
    FittedPlacement,
    PlacementStore,
    ProfileAccumulator,
    fit_frames,
    fit_nodes,
    fit_placement,
    placement_key,
    weights_digest,
)
from avo_xai.attribution.quadrature import RULES, rule_for, rule_identity
from avo_xai.attribution.methods import (
    FrameProblem,
    IntegratedGradientsMethod,
    method_name,
    method_params,
    resolve_method,
)
from avo_xai.attribution.result import AttributionResult, FrameAttribution
from avo_xai.attribution.targets import resolve_target, target_name
from avo_xai.errors import AvoXaiError, NumericalError
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import RecurrentContext, run_context
from avo_xai.models.capabilities import frozen_step
from avo_xai.models.protocol import VOModel, device_of, state_to

#: the ``tolerance_safety`` that made the estimate a bound in every case measured from the black
#: baseline on random small ReLU networks (benchmarks/tolerance_safety.py and its results); from a
#: baseline close to the frames no factor was
TOLERANCE_SAFETY_BOUND = 4.0


@dataclass(frozen=True)
class AttributionSettings:
    """What an attribution explains and how (every method; ``steps``, ``tolerance``,
    ``tolerance_safety`` and ``max_steps`` are IG's). ``target``: a name
    (:data:`~avo_xai.attribution.targets.TARGETS`) or a callable ``(xi (B, 6), T_star) -> (B,)``;
    ``baseline``: a name (:data:`~avo_xai.attribution.baselines.BASELINES`, or ``frame-K``), a
    motion baseline (:class:`~avo_xai.attribution.baselines.FrameBaseline`), a tensor like the
    frame or a callable ``(image, seed) -> image``, images in [0, 1] as every input of an
    explanation. Callables are named by their ``name`` attribute in results and cache keys; one
    without a name is never cached.

    ``tolerance`` refines IG until an *estimate* of the relative L2 error of the maps, times
    ``tolerance_safety``, is at most this, or the next refinement would pass ``max_steps``. What
    is estimated depends on the rule that runs (:attr:`resolved_rule`). The fitted placement
    (the default with a tolerance; :mod:`~avo_xai.attribution.placement`: fitted once per
    checkpoint, target, baseline and input size on a few frames and kept beside the attribution
    cache) starts at the points its error constant says the tolerance needs and refines the cells
    where this frame's estimate is largest; without a tolerance it takes ``steps`` points
    (rounded up to a multiple of 3). Its estimate costs no evaluations; the fit's do, and are
    counted on the first frame computed after it. The nested rule goes up its levels of 4, 12,
    36, ... points and estimates the error of a level from its difference to the level below
    (``|I_k - I_(k-1)| / sqrt(10)``). Both report completeness, not iterate on it.
    Gauss-Legendre starts at ``steps`` and doubles them until both the completeness error and the
    difference to the result of half the steps are within it. An estimate is not a bound: the
    true error can exceed it, and ``tolerance_safety`` above 1 (the estimate multiplied by it
    before the comparison) buys margin at the price of more steps (:data:`TOLERANCE_SAFETY_BOUND`
    made the nested rule's a bound in the cases measured from the black baseline). Without a
    tolerance ``max_steps`` is not used."""

    target: str | Callable = "trans_norm"
    baseline: str | Callable | torch.Tensor = "black"
    steps: int = 50
    internal_batch: int | None = None  # None: as many steps as fit the memory budget
    tolerance: float | None = None  # refine until the estimated error (times tolerance_safety) <= it
    max_steps: int = 400
    warn_above: float = 0.05  # completeness warning threshold
    compile: bool = False  # torch.compile of the frozen encoder (on CPUs no faster than eager
    # channels_last, and slow to compile cold: see the README's performance section)
    seed: int = 0
    rule: str = "auto"  # gausslegendre, nested (attribution.quadrature: levels that reuse every evaluation
    # and estimate their error), fitted (attribution.placement: the model's fitted placement), or auto:
    # fitted with a tolerance, Gauss-Legendre without
    tolerance_safety: float = 1.0  # the error estimate is multiplied by this before it is compared

    def __post_init__(self) -> None:
        if self.rule not in ("auto", *RULES):
            raise AvoXaiError(f"rule {self.rule!r}: give auto or one of {', '.join(RULES)}")
        if self.tolerance is not None and not (0.0 <= float(self.tolerance) <= 1.0):  # NaN fails too
            raise AvoXaiError(f"--tolerance {self.tolerance}: give a relative error between 0 and 1, e.g. 0.01")
        if not (1.0 <= float(self.tolerance_safety) <= 1000.0):  # NaN fails too
            raise AvoXaiError(f"--tolerance-safety {self.tolerance_safety}: give a factor of at least 1 (1: the "
                              f"estimate as it is; {TOLERANCE_SAFETY_BOUND:g} made it a bound in the cases measured "
                              "from the black baseline)")
        if self.steps < 2:
            raise AvoXaiError(f"--steps {self.steps}: IG needs at least 2 steps")
        # max_steps caps the refinement of a tolerance; only Gauss-Legendre's starts at steps
        if self.tolerance is not None and self.resolved_rule == "gausslegendre" and self.max_steps < self.steps:
            raise AvoXaiError(f"max_steps {self.max_steps} is below steps {self.steps}, where the Gauss-Legendre "
                              "refinement of a tolerance starts; raise max_steps or lower steps")

    def to_dict(self) -> dict:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["target"], out["baseline"] = self.target_name, self.baseline_name
        return out

    @property
    def target_name(self) -> str | None:
        return target_name(self.target)

    @property
    def resolved_rule(self) -> str:
        """The rule IG integrates with: ``rule``, where ``auto`` is the fitted placement with a
        tolerance (benchmarks/ig_accuracy.py: fewer evaluations than the nested rule for the same
        true error on both shipped models) and Gauss-Legendre without."""
        if self.rule != "auto":
            return self.rule
        return "fitted" if self.tolerance is not None else "gausslegendre"

    @property
    def baseline_name(self) -> str | None:
        return baseline_name(self.baseline)


def _resolve_any_baseline(baseline):
    """(per-image callable or None, motion baseline or None)."""
    if isinstance(baseline, str) and baseline not in IMAGE_BASELINES:
        baseline = parse_baseline(baseline)
    if is_pair_baseline(baseline):
        return None, baseline
    return resolve_baseline(baseline), None



def _ig_result(name: str, frame: int, attr: torch.Tensor, f_x: float, f_b: float, steps: int, evaluations: int,
               estimate: float = float("nan")) -> FrameAttribution:
    """The IG result of one frame from its (6, H, W) attribution; NaN anywhere is an error."""
    result = FrameAttribution(frame=frame, prev=attr[:3].numpy().astype(np.float32),
                              cur=attr[3:].numpy().astype(np.float32), f_input=f_x, f_baseline=f_b,
                              delta=float(attr.double().sum()) - (f_x - f_b), steps=steps,
                              quadrature_error=estimate, gradient_evaluations=evaluations)
    if not (np.isfinite(result.prev).all() and np.isfinite(result.cur).all()):
        raise NumericalError(f"{name}: attribution of frame {frame} holds NaN; try another --baseline or target")
    return result

class SequenceExplainer:
    """Attributions of one model over frames of one sequence, by one method (IG by default).

    ``model`` is any :class:`~avo_xai.models.protocol.VOModel` on any device; ``checkpoint`` is
    what results record of it (a :class:`~avo_xai.models.vonet.checkpoint.Checkpoint` or a
    :class:`~avo_xai.models.protocol.ModelCard`: sha256, architecture, input size, target
    covariance). ``method``: a name of :data:`~avo_xai.attribution.methods.METHODS` or a method
    object. IG runs on the model's frozen step where it offers one, every other model and
    method on the explained function. ``labels(frame, size)``: the segmentation ids of a frame,
    for methods that ablate categories.
    """

    def __init__(self, model: VOModel, checkpoint, settings: AttributionSettings = AttributionSettings(),
                 name: str | None = None, method="ig", labels: Callable | None = None) -> None:
        self.model = model.eval()
        self.ckpt = checkpoint
        self.settings = settings
        self.name = name or checkpoint.arch
        self.device = device_of(self.model)
        self.target = resolve_target(settings.target, checkpoint.target_cov)
        self.baseline, self.pair_baseline = _resolve_any_baseline(settings.baseline)
        self.method = resolve_method(method)
        self.method_name = method_name(self.method)
        self.method_params = method_params(self.method)
        self.labels = labels
        self.is_ig = isinstance(self.method, IntegratedGradientsMethod)
        self._extras: dict = {}
        self.placement: FittedPlacement | None = None  # the fitted rule's, once loaded or fitted
        self._fit_charge = 0  # evaluations of a fit not yet counted on a frame
        step = frozen_step(self.model) if self.is_ig else None
        self.fast = step is not None
        self.compiled = False
        h, w = model.input_size
        if self.fast:
            self.step = step
            self._features: Callable = self.step.features_from_stem
            if settings.compile:
                self._features = torch.compile(self.step.features_from_stem, dynamic=False)
                self.compiled = True
            per_step = self.step.bytes_per_sample((h, w), self.device)
            # the path is integrated in the output space of the affine first convolution (the same
            # straight line as in input space); captum returns the integrated gradient there, and
            # attribute_frame pulls it back to the pixels and multiplies by (input - baseline)
            self._ig = IntegratedGradients(self._forward, multiply_by_inputs=False)
        else:
            probe = torch.zeros(1, 3, h, w, device=self.device)
            pair = torch.cat([self.model.preprocess(probe)] * 2, dim=1)
            per_step = step_bytes(self.model, pair, self.model.initial_state(1, pair))
        self.auto_batch = steps_per_batch(per_step, self.device)

    # -- the frozen path -------------------------------------------------------------------------
    def _forward(self, z, h, c, T_star, features: Callable | None = None):
        out = self.step.lstm_step((features or self._features)(z), h, c)  # checks the state layout
        return self.target(self.step.decode(out), T_star)

    def _value(self, z, state, T_star) -> torch.Tensor:
        # eager: a compiled encoder would recompile for this batch size
        with torch.no_grad():
            return self._forward(z, state[0], state[1], T_star, features=self.step.features_from_stem)

    def _stem(self, prev, cur) -> tuple[torch.Tensor, torch.Tensor]:
        """The pair in the network's input space and its stem output (the frozen path)."""
        pair = torch.cat([self.model.preprocess(prev), self.model.preprocess(cur)], dim=1)
        return pair, self.step.stem_output(pair)

    # -- the fitted placement --------------------------------------------------------------------
    @property
    def uses_placement(self) -> bool:
        """Whether IG integrates by the model's fitted placement (``rule="fitted"``)."""
        return self.is_ig and self.settings.resolved_rule == "fitted"

    def rule_identity(self) -> str | None:
        """What the cache key records of the rule (the fitted placement's digest where it runs)."""
        if self.uses_placement:
            return "fitted-placement(not fitted)" if self.placement is None else self.placement.name
        return rule_identity(self.settings.resolved_rule)

    def placement_key(self) -> dict | None:
        """What the fitted placement is kept under, or None where the model or settings cannot be
        told apart (no checkpoint hash, unnamed target or baseline: fitted for this engine only)."""
        s = self.settings
        if not self.ckpt.sha256 or s.target_name is None or s.baseline_name is None:
            return None
        return placement_key(self.ckpt.sha256, s.target_name, s.baseline_name, self.model.input_size,
                             weights_digest(self.model))

    def use_placement(self, placement: FittedPlacement) -> None:
        """Integrate by ``placement`` (e.g. one fitted on other frames)."""
        self.placement = placement

    def prepare_placement(self, stack: FrameStack, frames: range, context: RecurrentContext | None = None,
                          T_star: dict[int, torch.Tensor] | None = None, cache=None,
                          store: PlacementStore | None = None) -> FittedPlacement:
        """The model's fitted placement: kept beside ``cache`` (or in ``store``; default: the
        user's cache folder), else fitted on frames evenly spaced over ``frames`` and kept."""
        if self.placement is not None:
            return self.placement
        key = self.placement_key()
        if key is None:
            self.placement = self.fit_placement(stack, fit_frames(frames), context, T_star)
            return self.placement
        if store is None:
            root = getattr(cache, "root", None)
            store = PlacementStore(None if root is None else Path(root) / "placements")
        with store.locked(key):
            found = store.get(key)
            if found is None:
                found = self.fit_placement(stack, fit_frames(frames), context, T_star, key)
                store.put(found)
        self.placement = found
        return found

    def fit_placement(self, stack: FrameStack, frames: list[int], context: RecurrentContext | None = None,
                      T_star: dict[int, torch.Tensor] | None = None, key: dict | None = None) -> FittedPlacement:
        """Fit a placement on ``frames`` of ``stack`` (:func:`~avo_xai.attribution.placement.fit_placement`);
        its evaluations are counted on the next frame this engine computes."""
        context = context or self.context(stack)
        profiles = []
        with retained_heap():
            for t in frames:
                prev, cur = self._inputs(stack, t)
                reference = context.reference_before(t)
                t_star = None if T_star is None else T_star[t].to(self.device)
                prepared = self._prepare(prev, cur, state_to(context.state_before(t), self.device), t, t_star,
                                         None if reference is None else reference.to(self.device),
                                         self.pair_baselines(stack, t))
                profiles.append(self._profile(prepared, t))
        return fit_placement(profiles, key or self.placement_key())

    def _profile(self, prepared, frame: int):
        """The fit's samples of one frame's integrand (:class:`~avo_xai.attribution.placement.ProfileAccumulator`)."""
        acc = ProfileAccumulator(frame)
        alphas, _ = fit_nodes()
        batch = self.settings.internal_batch or self.auto_batch
        for k in range(0, len(alphas), batch):
            rows = self._row_gradients(prepared, alphas[k:k + batch])
            acc.add(self._pull_back_rows(rows, prepared).double().cpu().numpy())
        self._fit_charge += len(alphas)
        return acc.profile()

    # -- both paths ------------------------------------------------------------------------------
    def function(self, state, T_star=None, reference=None) -> ExplainedFunction:
        """The explained function of a frame whose state before the step is ``state``."""
        return ExplainedFunction(self.model, self.target, state=state, reference=reference, t_star=T_star)

    def _inputs(self, stack: FrameStack, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames t-1 and t, (1, 3, H, W) each, images in [0, 1] (every path, every method)."""
        k = t - stack.frames.start
        images = stack.images(k - 1, k + 1).to(self.device)
        return images[0:1], images[1:2]

    def _baselines(self, prev, cur, frame: int) -> tuple[torch.Tensor, torch.Tensor]:
        if self.baseline is None:
            raise AvoXaiError(f"baseline {self.pair_baseline.name} replaces the whole pair from the sequence; "
                              "pass baselines= to attribute_frame, or use explain()")
        seed = self.settings.seed * 1000003 + 2 * frame
        return self.baseline(prev, seed), self.baseline(cur, seed + 1)

    def explained_function(self, prev, cur, state, T_star=None, reference=None) -> torch.Tensor:
        """F(x) for one frame (what IG integrates), for checks and notebooks; images in [0, 1]."""
        if self.fast:
            return self._value(self._stem(prev, cur)[1], state, T_star)
        return torch.tensor(self.function(state, T_star, reference).value(prev, cur))

    def pair_baselines(self, stack: FrameStack, t: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """A motion baseline's two images for frame t (in [0, 1]), or None for per-image
        baselines (computed from the frames themselves)."""
        if self.pair_baseline is None:
            return None
        bp, bc = self.pair_baseline.pair_images(stack, t)
        return bp.to(self.device), bc.to(self.device)

    def attribute_frame(self, prev: torch.Tensor, cur: torch.Tensor, state, frame: int,
                        T_star: torch.Tensor | None = None, steps: int | None = None,
                        reference: torch.Tensor | None = None, baselines=None) -> FrameAttribution:
        """One frame: images (1, 3, H, W) in [0, 1], the state before the step batch-first;
        ``baselines``: both baseline images in the same space (default: the settings' per-image
        baseline)."""
        with retained_heap():  # no page faults on every step's activations
            if not self.is_ig:
                return self._attribute_method(prev, cur, state, frame, T_star, reference, baselines)
            return self._attribute_frame(prev, cur, state, frame, T_star, steps, reference, baselines)

    def _attribute_method(self, prev, cur, state, frame, T_star, reference, baselines) -> FrameAttribution:
        """Any method of :mod:`~avo_xai.attribution.methods` on the explained function."""
        t0 = time.perf_counter()
        bp, bc = baselines if baselines is not None else self._baselines(prev, cur, frame)
        fn = self.function(state, T_star, reference)
        f_x, f_b = fn.value(prev, cur), fn.value(bp, bc)
        labels = None
        if self.labels is not None:
            size = tuple(prev.shape[-2:])
            labels = (np.asarray(self.labels(frame - 1, size)), np.asarray(self.labels(frame, size)))
        problem = FrameProblem(forward=fn, prev=prev, cur=cur, base_prev=bp, base_cur=bc, args=(), frame=frame,
                               seed=self.settings.seed * 1000003 + 2 * frame, model=self.model, steps=self.settings.steps,
                               internal_batch=self.settings.internal_batch or self.auto_batch, labels=labels)
        a_prev, a_cur = self.method(problem)
        a_prev, a_cur = a_prev.detach().cpu()[0], a_cur.detach().cpu()[0]
        delta = (float(a_prev.double().sum() + a_cur.double().sum()) - (f_x - f_b)
                 if getattr(self.method, "completeness", False) else float("nan"))
        result = FrameAttribution(frame=frame, prev=a_prev.numpy().astype(np.float32),
                                  cur=a_cur.numpy().astype(np.float32), f_input=f_x, f_baseline=f_b, delta=delta,
                                  steps=self.settings.steps, gradient_evaluations=fn.gradient_evaluations)
        self._extras.update(problem.extras)
        if not (np.isfinite(result.prev).all() and np.isfinite(result.cur).all()):
            raise NumericalError(f"{self.name}: {self.method_name} attribution of frame {frame} holds NaN; try "
                                 "another --baseline or target")
        result.seconds = time.perf_counter() - t0
        return result

    def _integrate(self, prev, cur, bp, bc, fn, T_star, state, steps, batch, z=None):
        if self.fast:
            z_x, z_b, pair, base = z
            grad_z = self._ig.attribute(z_x, baselines=z_b, additional_forward_args=(state[0], state[1], T_star),
                                        n_steps=steps, method="gausslegendre", internal_batch_size=batch)
            return ((pair - base) * self.step.stem_input_gradient(grad_z, pair.shape))[0]
        a_prev, a_cur = IntegratedGradients(fn).attribute((prev, cur), baselines=(bp, bc), n_steps=steps,
                                                          method="gausslegendre", internal_batch_size=batch)
        return torch.cat([a_prev, a_cur], dim=1)[0]

    def _gradient_sum(self, prev, cur, bp, bc, fn, T_star, state, alphas, weights, batch, z=None):
        """sum_i weights_i * grad F(b + alphas_i (x - b)): in the stem's output space (fast path,
        (1, C, h, w)) or per image ((1, 3, H, W) twice). captum's IG takes no points of our own,
        so the nested rule sums the gradients here, ``batch`` points a call."""
        def column(v, like):
            return torch.as_tensor(v, dtype=like.dtype, device=like.device).view(-1, *[1] * (like.dim() - 1))

        if self.fast:
            z_x, z_b = z[0], z[1]
            total = torch.zeros_like(z_x)
            for k in range(0, len(alphas), batch):
                a = column(alphas[k:k + batch], z_x)
                zz = (z_b + a * (z_x - z_b)).requires_grad_(True)
                rows = len(a)
                h, c = (t.expand(rows, *t.shape[1:]).contiguous() for t in state)
                t_star = None if T_star is None else T_star.expand(rows, *T_star.shape[1:])
                (grad,) = torch.autograd.grad(self._forward(zz, h, c, t_star).sum(), zz)
                total += (column(weights[k:k + batch], grad) * grad).sum(0, keepdim=True)
            return total
        totals = [torch.zeros_like(prev), torch.zeros_like(cur)]
        for k in range(0, len(alphas), batch):
            a = column(alphas[k:k + batch], prev)
            p = (bp + a * (prev - bp)).requires_grad_(True)
            q = (bc + a * (cur - bc)).requires_grad_(True)
            grads = torch.autograd.grad(fn(p, q).sum(), (p, q))
            for i, g in enumerate(grads):
                totals[i] += (column(weights[k:k + batch], g) * g).sum(0, keepdim=True)
        return totals

    def _pull_back(self, total, n, prev, cur, bp, bc, z=None) -> torch.Tensor:
        """The attribution (6, H, W) of a gradient sum over ``n`` points."""
        if self.fast:
            pair, base = z[2], z[3]
            return ((pair - base) * self.step.stem_input_gradient(total / n, pair.shape))[0].detach().cpu()
        return torch.cat([(prev - bp) * total[0] / n, (cur - bc) * total[1] / n], dim=1)[0].detach().cpu()

    def _attribute_nested(self, prev, cur, bp, bc, fn, f_x, f_b, T_star, state, frame, z, t0) -> FrameAttribution:
        """IG by the nested midpoint rule: one level of at least ``steps`` points, or with a
        tolerance the levels from the first up, each reusing the last, until the estimated error
        of the maps is within it (or the next level would pass ``max_steps``)."""
        s, rule = self.settings, rule_for(self.settings.resolved_rule)
        level = 0 if s.tolerance is not None else rule.level_for(s.steps)
        total, evaluations, coarse = None, 0, None
        for k in range(level + 1):  # the levels below the one asked for are its points too
            a, w = rule.new_nodes(k)
            part = self._gradient_sum(prev, cur, bp, bc, fn, T_star, state, a, w, s.internal_batch or self.auto_batch, z)
            total = part if total is None else (
                total + part if self.fast else [t + p for t, p in zip(total, part)])
            evaluations += len(a)
            if k == level - 1:  # the level below comes free, and with it the error estimate
                coarse = self._pull_back(total, rule.level_size(k), prev, cur, bp, bc, z)
        attr = self._pull_back(total, rule.level_size(level), prev, cur, bp, bc, z)
        estimate = float("nan") if coarse is None else rule.estimate(attr.double().numpy(), coarse.double().numpy())
        # the tolerance holds the estimated error of the maps (times the safety factor); completeness
        # (a sum, ill-conditioned where F(x) - F(b) is small) is reported and warned about, not iterated on
        while s.tolerance is not None:
            if s.tolerance_safety * estimate <= s.tolerance or rule.level_size(level + 1) > s.max_steps:
                break
            level += 1
            a, w = rule.new_nodes(level)
            part = self._gradient_sum(prev, cur, bp, bc, fn, T_star, state, a, w, s.internal_batch or self.auto_batch, z)
            total = total + part if self.fast else [t + p for t, p in zip(total, part)]
            evaluations += len(a)
            coarse, attr = attr, self._pull_back(total, rule.level_size(level), prev, cur, bp, bc, z)
            estimate = rule.estimate(attr.double().numpy(), coarse.double().numpy())
        result = _ig_result(self.name, frame, attr, f_x, f_b, rule.level_size(level), evaluations, estimate)
        result.seconds = time.perf_counter() - t0
        return result

    def _prepare(self, prev, cur, state, frame, T_star, reference, baselines) -> dict:
        """What every rule integrates of one frame: inputs, baselines, F at both ends and, on the
        frozen path, the stem outputs."""
        bp, bc = baselines if baselines is not None else self._baselines(prev, cur, frame)
        fn = None
        if self.fast:
            (pair, z_x), (base, z_b) = self._stem(prev, cur), self._stem(bp, bc)
            f_x, f_b = float(self._value(z_x, state, T_star)), float(self._value(z_b, state, T_star))
            z = (z_x, z_b, pair, base)
        else:
            fn = self.function(state, T_star, reference)
            f_x, f_b = fn.value(prev, cur), fn.value(bp, bc)
            z = None
        return {"prev": prev, "cur": cur, "bp": bp, "bc": bc, "fn": fn, "f_x": f_x, "f_b": f_b, "T_star": T_star,
                "state": state, "z": z}

    def _row_gradients(self, p: dict, alphas) -> torch.Tensor:
        """grad F at ``b + alphas_i (x - b)``, one row a point: in the stem's output space on the
        frozen path ((B, h, w, C)), w.r.t. both images (B, 6, H, W) on the generic one."""
        if self.fast:
            z_x, z_b = p["z"][0], p["z"][1]
            a = torch.as_tensor(alphas, dtype=z_x.dtype, device=z_x.device).view(-1, 1, 1, 1)
            zz = (z_b + a * (z_x - z_b)).requires_grad_(True)
            rows = len(a)
            h, c = (t.expand(rows, *t.shape[1:]).contiguous() for t in p["state"])
            t_star = None if p["T_star"] is None else p["T_star"].expand(rows, *p["T_star"].shape[1:])
            (grad,) = torch.autograd.grad(self._forward(zz, h, c, t_star).sum(), zz)
            return grad
        prev, cur, bp, bc = p["prev"], p["cur"], p["bp"], p["bc"]
        a = torch.as_tensor(alphas, dtype=prev.dtype, device=prev.device).view(-1, 1, 1, 1)
        q_prev = (bp + a * (prev - bp)).requires_grad_(True)
        q_cur = (bc + a * (cur - bc)).requires_grad_(True)
        return torch.cat(torch.autograd.grad(p["fn"](q_prev, q_cur).sum(), (q_prev, q_cur)), dim=1)

    def _pull_back_rows(self, rows: torch.Tensor, p: dict) -> torch.Tensor:
        """Attribution maps (B, 6, H, W) of gradients (or weighted sums of them) from :meth:`_row_gradients`."""
        if self.fast:
            pair, base = p["z"][2], p["z"][3]
            return (pair - base) * self.step.stem_input_gradient(rows, (len(rows), *pair.shape[1:]))
        return torch.cat([p["prev"] - p["bp"], p["cur"] - p["bc"]], dim=1) * rows

    def _attribute_fitted(self, p: dict, frame: int, steps: int, t0: float) -> FrameAttribution:
        """IG by the model's fitted placement (:meth:`FittedPlacement.integrate
        <avo_xai.attribution.placement.FittedPlacement.integrate>`); a placement not yet loaded is
        fitted on this frame."""
        s = self.settings
        if self.placement is None:
            self.placement = fit_placement([self._profile(p, frame)], self.placement_key())
        batch = s.internal_batch or self.auto_batch

        def evaluate(alphas, weights, groups, n_groups):
            sums = [None] * n_groups
            for k in range(0, len(alphas), batch):
                rows = self._row_gradients(p, alphas[k:k + batch])
                w = torch.as_tensor(weights[k:k + batch], dtype=rows.dtype, device=rows.device)
                rows = w.view(-1, *[1] * (rows.dim() - 1)) * rows
                part = groups[k:k + batch]
                for g in np.unique(part):
                    block = rows[torch.as_tensor(part == g, device=rows.device)].sum(0, keepdim=True)
                    sums[g] = block if sums[g] is None else sums[g] + block
            return sums

        def norm(x) -> float:
            return float(torch.linalg.vector_norm(self._pull_back_rows(x, p).double()))

        total, estimate, points = self.placement.integrate(
            evaluate, norm, tolerance=s.tolerance, safety=s.tolerance_safety, max_steps=s.max_steps,
            cells=None if s.tolerance is not None else max(1, -(-steps // 3)))
        attr = self._pull_back_rows(total, p)[0].detach().cpu()
        evaluations, self._fit_charge = points + self._fit_charge, 0
        result = _ig_result(self.name, frame, attr, p["f_x"], p["f_b"], points, evaluations, estimate)
        result.seconds = time.perf_counter() - t0
        return result

    def _attribute_frame(self, prev, cur, state, frame, T_star, steps, reference, baselines) -> FrameAttribution:
        s = self.settings
        steps = steps or s.steps
        t0 = time.perf_counter()
        p = self._prepare(prev, cur, state, frame, T_star, reference, baselines)
        bp, bc, fn, f_x, f_b, z = p["bp"], p["bc"], p["fn"], p["f_x"], p["f_b"], p["z"]
        if s.resolved_rule == "fitted":
            return self._attribute_fitted(p, frame, steps, t0)
        if s.resolved_rule == "nested":
            return self._attribute_nested(prev, cur, bp, bc, fn, f_x, f_b, T_star, state, frame, z, t0)
        previous, evaluations = None, 0
        while True:
            batch = divisor_at_most(steps, s.internal_batch or self.auto_batch)
            attr = self._integrate(prev, cur, bp, bc, fn, T_star, state, steps, batch, z).detach().cpu()
            evaluations += steps  # one forward+backward of the pair per point, every round counted
            result = _ig_result(self.name, frame, attr, f_x, f_b, steps, evaluations)
            if s.tolerance is None:
                break
            if previous is not None:  # the quadrature error estimate: n against n/2 steps
                result.quadrature_error = float((attr - previous).double().norm() / attr.double().norm().clamp_min(1e-30))
                if ((result.completeness <= s.tolerance and s.tolerance_safety * result.quadrature_error <= s.tolerance)
                        or steps >= s.max_steps):
                    break
            elif steps >= s.max_steps:
                break
            previous, steps = attr, min(2 * steps, s.max_steps)
        result.seconds = time.perf_counter() - t0
        return result

    def context(self, stack: FrameStack) -> RecurrentContext:
        """The recurrent context of ``stack`` for this model (one forward pass)."""
        return run_context(self.model, stack)

    def explain(self, stack: FrameStack, frames: range, context: RecurrentContext | None = None,
                T_star: dict[int, torch.Tensor] | None = None, cache=None,
                progress: bool = True, data_label: str = "") -> AttributionResult:
        """Attribute each frame of ``frames`` (sequence indices; frame 0 has no pair)."""
        s = self.settings
        t0 = time.perf_counter()
        self._check_range(stack, frames, context, T_star)
        context = context or self.context(stack)
        result = self.empty_result(stack, data_label, context.seconds)
        result.frames.extend(self.explain_iter(stack, frames, context, T_star, cache, progress))
        result.seconds = time.perf_counter() - t0
        result.extras = dict(self._extras)
        message = completeness_warning(self.name, result.frames, s.warn_above, what=self.method_name,
                                       tolerance=s.tolerance if self.method_name == "ig" else None)
        if message:
            warnings.warn(message, stacklevel=2)
        return result

    def empty_result(self, stack: FrameStack, data_label: str = "", context_seconds: float = 0.0) -> AttributionResult:
        """The result record of this engine's model and settings, without frames."""
        s = self.settings
        return AttributionResult(model=self.name, arch=self.ckpt.arch, checkpoint_sha256=self.ckpt.sha256 or "",
                                 seq=stack.sequence.seq, target=s.target_name or "custom",
                                 baseline=s.baseline_name or "custom", steps=s.steps,
                                 input_size=tuple(self.ckpt.input_size), context_seconds=context_seconds,
                                 data=data_label, method=self.method_name,
                                 signed=bool(getattr(self.method, "signed", True)))

    def _check_range(self, stack: FrameStack, frames: range, context, T_star) -> None:
        check_frames(stack, frames, context, needs_ground_truth=self.settings.target_name == "loss" and T_star is None)

    def explain_iter(self, stack: FrameStack, frames: range, context: RecurrentContext | None = None,
                     T_star: dict[int, torch.Tensor] | None = None, cache=None,
                     progress: bool = True) -> Iterator[FrameAttribution]:
        """The attributions of ``frames`` one at a time, each put in ``cache`` as it is made, so a
        caller that writes them out holds one frame's maps at a time (long runs, shards)."""
        self._check_range(stack, frames, context, T_star)
        context = context or self.context(stack)
        if self.uses_placement:  # before the cache is asked: its key holds the placement's digest
            self.prepare_placement(stack, frames, context, T_star, cache)
        with retained_heap():  # across frames too: each frame's first steps would fault again
            for t in tqdm(frames, desc=f"IG {self.name} seq {stack.sequence.seq}", unit="frame",
                          disable=not progress, leave=False):
                t_star = None if T_star is None else T_star[t].to(self.device)
                # the cache key covers the frames 0..t of the stack (pair and recurrent state)
                # and the target's ground truth, so changed input never hits
                fa = cache.get(self, stack, t, t_star) if cache is not None else None
                if fa is None:
                    prev, cur = self._inputs(stack, t)
                    reference = context.reference_before(t)
                    fa = self.attribute_frame(prev, cur, state_to(context.state_before(t), self.device), t, t_star,
                                              reference=None if reference is None else reference.to(self.device),
                                              baselines=self.pair_baselines(stack, t))
                    if cache is not None:
                        cache.put(self, stack, fa, t_star)
                yield fa


__all__ = ["TOLERANCE_SAFETY_BOUND", "AttributionSettings", "SequenceExplainer", "completeness_warning",
           "memory_budget"]
