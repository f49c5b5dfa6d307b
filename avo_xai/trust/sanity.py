"""Sanity checks by model-parameter randomisation (Adebayo et al., "Sanity Checks for Saliency
Maps", NeurIPS 2018).

A saliency method that explains the *model* must give different maps once the model's learned
weights are destroyed. The cascading check re-initialises the network from the output down to
the input, one stage more each time, and compares every stage's maps with the trained model's:
Spearman rank correlation and SSIM per frame. Maps that barely change are explaining the input
(edges, intensity), not the network, and the check flags them.

The explained quantity is a callable ``explain(model) -> (N, H, W) maps``, so any method and any
torch model can be checked; :func:`ig_explainer` builds one on the project's integrated gradients.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from scipy.stats import spearmanr
from skimage.metrics import structural_similarity
from torch import nn

from avo_xai._progress import tqdm
from avo_xai.errors import AvoXaiError
from avo_xai.report.html import Section
from avo_xai.trust.base import CheckOutput, TrustCheck, register_check, rows
from avo_xai.trust.report import figure_of

#: A cascade stage: its name and the modules it re-initialises.
Stage = tuple[str, list[nn.Module]]
Explain = Callable[[nn.Module], np.ndarray]

#: Mean Spearman correlation at full randomisation above which a method is flagged (see
#: :meth:`SanityResult.flagged`).
DEFAULT_FLAG_THRESHOLD = 0.5
VARIANTS = ("cascading", "independent")


# -- stages ------------------------------------------------------------------------------------

def cascade_stages(model: nn.Module) -> list[Stage]:
    """The stages of a cascade, from the output down to the input.

    For a :class:`~avo_xai.models.vonet.VONet`: ``head``, ``lstm``, ``attention`` (AVO only), then
    the encoder blocks from the last to ``conv1``, by the encoder's own child names. For any other
    module this is a heuristic: every leaf module that holds parameters, in reverse registration
    order (registration usually follows the forward pass, but need not; parameters held by
    non-leaf modules are in no stage). Pass your own list of ``(name, [modules])`` where it
    does not fit."""
    from avo_xai.models.capabilities import randomisation_stages

    if not isinstance(model, nn.Module):
        raise AvoXaiError(f"sanity checks need a torch module (torch.nn.Module), not {type(model).__name__}; "
                          "pass the network itself, not a wrapper or a checkpoint")
    own = randomisation_stages(model)
    if own is not None:
        return own
    leaves = [(name, m) for name, m in model.named_modules()
              if not any(True for _ in m.children()) and any(True for _ in m.parameters(recurse=False))]
    if not leaves:
        raise AvoXaiError(f"{type(model).__name__} has no parameterised layers to randomise; pass stages "
                          "explicitly or check the model")
    return [(name or type(m).__name__, [m]) for name, m in reversed(leaves)]


def _stage_seed(seed: int, index: int) -> int:
    """A seed per (seed, stage): a stage gets the same random weights in every copy."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])


@torch.no_grad()
def _reinitialise(module: nn.Module) -> None:
    """``reset_parameters`` of every submodule that has it (BatchNorm: running statistics too);
    the direct parameters of the others drawn from a normal with the parameter's own
    root-mean-square as standard deviation (the scale is kept, the learned values are not)."""
    for sub in module.modules():
        reset = getattr(sub, "reset_parameters", None)
        if callable(reset):
            reset()
            continue
        for p in sub.parameters(recurse=False):
            rms = float(p.detach().float().pow(2).mean().sqrt()) if p.numel() else 0.0
            p.normal_(0.0, rms)


def _qualified_names(model: nn.Module, stages: Sequence[Stage]) -> list[list[str]]:
    names = {id(m): n for n, m in model.named_modules()}
    out = []
    for name, modules in stages:
        found = []
        for m in modules:
            if id(m) not in names:
                raise AvoXaiError(f"stage {name!r} holds a {type(m).__name__} that is not part of the model; "
                                  "build the stages from this model (cascade_stages(model))")
            found.append(names[id(m)])
        out.append(found)
    return out


def randomised(model: nn.Module, stages: Sequence[Stage], upto: int, seed: int,
               independent: bool = False) -> nn.Module:
    """A deep copy of ``model`` with stages ``0..upto`` re-initialised (``independent``: stage
    ``upto`` only); the original is never touched.

    Re-initialisation is :func:`_reinitialise` under a seed derived from ``seed`` and the stage
    index, so a copy is deterministic and a stage's random weights are the same whichever
    ``upto`` or variant asked for them."""
    if not isinstance(model, nn.Module):
        raise AvoXaiError(f"sanity checks need a torch module (torch.nn.Module), not {type(model).__name__}")
    if not 0 <= upto < len(stages):
        raise AvoXaiError(f"stage index {upto} is out of range for {len(stages)} stages; use 0..{len(stages) - 1}")
    names = _qualified_names(model, stages)
    out = copy.deepcopy(model)
    devices = sorted({p.device.index or 0 for p in out.parameters() if p.is_cuda})
    for k in ([upto] if independent else range(upto + 1)):
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(_stage_seed(seed, k))
            for name in names[k]:
                _reinitialise(out.get_submodule(name))
    return out


# -- comparing maps ----------------------------------------------------------------------------

def unit_range(m: np.ndarray) -> np.ndarray:
    """Min-max normalisation to [0, 1] (a constant map becomes zeros)."""
    m = np.asarray(m, np.float64)
    lo, span = float(m.min()), float(np.ptp(m))
    return (m - lo) / span if span > 0 else np.zeros_like(m)


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two maps over all pixels; a constant map has no ranking to
    keep, so its correlation with anything is taken as 0."""
    a, b = np.ravel(a), np.ravel(b)
    if np.ptp(a) == 0 or np.ptp(b) == 0:
        return 0.0
    return float(spearmanr(a, b)[0])


def map_ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM of two maps, each min-max normalised to [0, 1] (data range 1, 7 x 7 uniform window,
    smaller for maps under 7 pixels a side)."""
    side = min(a.shape)
    if side < 3:
        raise AvoXaiError(f"maps of shape {a.shape} are too small for SSIM; explain at 3 x 3 pixels or more")
    win = min(7, side if side % 2 else side - 1)
    return float(structural_similarity(unit_range(a), unit_range(b), data_range=1.0, win_size=win))


def _maps(explain: Explain, model: nn.Module, what: str, like: np.ndarray | None = None) -> np.ndarray:
    maps = np.asarray(explain(model), dtype=np.float64)
    if maps.ndim != 3:
        raise AvoXaiError(f"explain returned an array of shape {maps.shape} for the {what} model; it must "
                          "return (N, H, W) maps, one per frame")
    if like is not None and maps.shape != like.shape:
        raise AvoXaiError(f"explain returned maps of shape {maps.shape} for the {what} model but {like.shape} "
                          "for the trained one; explain the same frames at the same size every time")
    if not np.isfinite(maps).all():
        raise AvoXaiError(f"explain returned NaN or infinite maps for the {what} model; check the method's "
                          "settings (baseline, target)")
    return maps


# -- the check ---------------------------------------------------------------------------------

@dataclass
class SanityResult:
    """Per frame and stage, how much the randomised model's maps still look like the trained
    model's. ``table``: stage_index, stage, frame, spearman, ssim; stage k is the model with
    stages 0..k re-initialised (``variant`` "cascading") or stage k only ("independent")."""

    table: pd.DataFrame
    stages: list[str]
    variant: str = "cascading"
    seconds: float = 0.0
    trained_maps: np.ndarray | None = field(default=None, repr=False)
    stage_maps: list[np.ndarray] | None = field(default=None, repr=False)

    def summary(self) -> pd.DataFrame:
        """Per stage: mean and sample sd over frames of spearman and ssim, in stage order."""
        g = self.table.groupby(["stage_index", "stage"], sort=True)[["spearman", "ssim"]]
        out = g.agg(["mean", "std"])
        out.columns = [f"{metric}_{stat.replace('std', 'sd')}" for metric, stat in out.columns]
        return out.reset_index()

    def flagged(self, threshold: float = DEFAULT_FLAG_THRESHOLD) -> bool:
        """Whether the maps barely change at full randomisation: the mean Spearman correlation of
        the last cascade stage (every stage re-initialised) is above ``threshold``.

        A map that ignores the model keeps a correlation near 1 however the weights change, and a
        method that does depend on them falls well below; 0.5 is the point past which most of a
        map's ranking survives the loss of everything the network learned. It stays above 0
        because a gradient times input method such as integrated gradients carries the input's own
        structure into the maps of any network, random or not."""
        if self.variant != "cascading":
            raise AvoXaiError("flagged() judges full randomisation, which only the cascading variant reaches; "
                              "rerun cascading_randomisation with independent=False")
        last = self.table[self.table["stage_index"] == len(self.stages) - 1]
        return bool(last["spearman"].mean() > threshold)

    def to_frame(self, model: str, method: str) -> pd.DataFrame:
        """Rows for trust.csv: model, method, check, metric (spearman or ssim), stage, value (the
        mean over frames), in stage order."""
        s = self.summary()
        check = f"{self.variant}_randomisation"
        rows = [{"model": model, "method": method, "check": check, "metric": metric, "stage": r["stage"],
                 "value": float(r[f"{metric}_mean"])}
                for metric in ("spearman", "ssim") for _, r in s.iterrows()]
        return pd.DataFrame(rows, columns=["model", "method", "check", "metric", "stage", "value"])


def cascading_randomisation(model: nn.Module, explain: Explain, stages: Sequence[Stage] | None = None,
                            seed: int = 0, independent: bool = False, keep_maps: bool = True) -> SanityResult:
    """Adebayo et al.'s model-parameter randomisation test.

    ``explain(model)`` returns the (N, H, W) saliency maps of N frames for a given model (for
    example |A| summed over channels and both images). The trained maps are computed once; then,
    for each stage k of ``stages`` (default :func:`cascade_stages`), the maps of the model with
    stages 0..k re-initialised (``independent``: stage k only), compared per frame with the
    trained ones by Spearman rank correlation (:func:`rank_correlation`) and by SSIM of the maps
    each min-max normalised to [0, 1] (:func:`map_ssim`). Maps are compared as ``explain`` gives
    them: return magnitudes for the |A| variant of the test. :func:`cascade_of_methods` checks
    several methods on one set of randomised copies."""
    return cascade_of_methods(model, lambda m: {"": explain(m)}, stages, seed, independent, keep_maps)[""]


def cascade_of_methods(model: nn.Module, explain: Callable[[nn.Module], dict[str, np.ndarray]],
                       stages: Sequence[Stage] | None = None, seed: int = 0, independent: bool = False,
                       keep_maps: bool = True, trained: dict[str, np.ndarray] | None = None,
                       progress: Callable[[int, int], None] | None = None) -> dict[str, SanityResult]:
    """:func:`cascading_randomisation` of several methods at once: ``explain(model)`` returns
    each method's (N, H, W) maps (name -> maps), so that each randomised copy is made once and
    whatever the methods share on it (its recurrent context) is computed once. ``trained``: every
    method's maps of the trained model where the caller has them already (else explained);
    ``progress(k, n)``: called after stage k of n. ``seconds`` of each result is the whole run's."""
    t0 = time.perf_counter()
    stages = list(cascade_stages(model) if stages is None else stages)
    if not stages:
        raise AvoXaiError("no stages to randomise; pass a non-empty list of (name, [modules])")
    given = explain(model) if trained is None else trained
    names = list(given)
    trained_maps = {name: _maps(lambda _m, got=got: got, model, "trained") for name, got in given.items()}
    for name, maps in trained_maps.items():
        flat = [k for k, m in enumerate(maps) if np.ptp(m) == 0]
        if flat:
            raise AvoXaiError(f"the trained model's map of frame {flat[0]} is constant, so there is nothing to "
                              "compare; check the method and the frames explained")
    rows = {name: [] for name in names}
    kept = {name: [] for name in names}
    for k, (stage, _modules) in enumerate(stages):
        found = explain(randomised(model, stages, k, seed, independent))
        for name in names:
            trained_k = trained_maps[name]
            maps = _maps(lambda _m, got=found[name]: got, model, f"randomised ({stage})", trained_k)
            for f in range(len(trained_k)):
                rows[name].append({"stage_index": k, "stage": stage, "frame": f,
                                   "spearman": rank_correlation(trained_k[f], maps[f]),
                                   "ssim": map_ssim(trained_k[f], maps[f])})
            if keep_maps:
                kept[name].append(maps.astype(np.float32))
        if progress is not None:
            progress(k + 1, len(stages))
    seconds = time.perf_counter() - t0
    return {name: SanityResult(table=pd.DataFrame(rows[name]), stages=[n for n, _ in stages],
                               variant=VARIANTS[int(independent)], seconds=seconds,
                               trained_maps=trained_maps[name].astype(np.float32) if keep_maps else None,
                               stage_maps=kept[name] if keep_maps else None)
            for name in names}


def ig_explainer(checkpoint, stack, frames: range, settings=None, which: str = "combined") -> Explain:
    """``explain`` for integrated gradients (:class:`~avo_xai.attribution.engine.SequenceExplainer`):
    the (N, H, W) magnitude maps ``which`` ("prev", "cur", "combined") of ``frames``.

    Randomised copies are recorded under the trained ``checkpoint`` (same sha256), so the cache
    is never used; completeness warnings are off (a random network's IG is not what is judged)."""
    from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer

    base = settings or AttributionSettings()
    quiet = AttributionSettings(**{**{k: getattr(base, k) for k in base.__dataclass_fields__}, "warn_above": math.inf})

    def explain(model: nn.Module) -> np.ndarray:
        ig = SequenceExplainer(model, checkpoint, quiet, name=getattr(checkpoint, "arch", None))
        return ig.explain(stack, frames, progress=False, cache=None).saliency_stack(which)

    return explain


# -- the trust check ---------------------------------------------------------------------------------
#: methods whose maps do not depend on the IG settings (steps, tolerance)
_STEP_FREE = ("saliency", "input_x_gradient")


def _same_maps(result, frames: range, quiet, settings) -> np.ndarray | None:
    """The trained maps of ``frames`` from the run's own attributions where the cascade's settings
    (``quiet``) would compute the same ones: a method that ignores the IG settings, or the same
    steps without a tolerance loop; computed afresh (None) where a frame is missing or was read
    from the cache (stored in float16)."""
    if not (result.method in _STEP_FREE or (quiet.steps == settings.steps and settings.tolerance is None)):
        return None
    if not isinstance(result.frames, list):
        return None
    by_frame = {fa.frame: fa for fa in result.frames}
    picked = [by_frame.get(t) for t in frames]
    if any(fa is None or fa.cached for fa in picked):
        return None
    return np.stack([fa.saliency() for fa in picked])


class SanityCheck(TrustCheck):
    """Cascading randomisation of every method's maps on a few evenly spaced frames."""

    name, title, files = "cascading_randomisation", "Sanity: cascading randomisation", ("sanity.csv",)

    def enabled(self, trust) -> bool:
        return bool(trust.sanity) and trust.sanity_frames > 0

    def run(self, ctx) -> CheckOutput:
        from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
        from avo_xai.inference.recurrent import run_context

        if not isinstance(ctx.model, nn.Module) or not ctx.attributions:
            return CheckOutput()
        s = ctx.settings
        quiet = AttributionSettings(**{**{k: getattr(s, k) for k in s.__dataclass_fields__},
                                       "steps": ctx.trust.sanity_steps, "tolerance": None, "warn_above": math.inf})
        chosen = ctx.spaced(ctx.trust.sanity_frames)
        methods = list(ctx.attributions)

        def explain(m: nn.Module, context=None, which=methods) -> dict[str, np.ndarray]:
            # one context pass per model (trained or randomised), shared by every method
            context = context or run_context(m.eval(), ctx.stack)
            return {method: SequenceExplainer(m, ctx.card, quiet, name=ctx.name, method=method, labels=ctx.labels)
                    .explain(ctx.stack, chosen, context=context, T_star=ctx.T_star, progress=False).saliency_stack()
                    for method in which}

        trained = {method: _same_maps(ctx.attributions[method], chosen, quiet, s) for method in methods}
        missing = [method for method, maps in trained.items() if maps is None]
        if missing:  # on the run's own context
            trained.update(explain(ctx.model, ctx.context, missing))
        bar = tqdm(total=len(cascade_stages(ctx.model)), desc=f"sanity {ctx.name}", unit="stage",
                   disable=not ctx.progress, leave=False)
        results = cascade_of_methods(ctx.model, explain, seed=ctx.trust.seed, keep_maps=False, trained=trained,
                                     progress=lambda k, n: bar.update())
        bar.close()
        parts, tables = [], []
        for method, result in results.items():
            parts += [result.to_frame(ctx.name, method),
                      rows(ctx.name, method, self.name, "flagged", "", float(result.flagged()))]
            tables.append(result.table.assign(model=ctx.name, method=method))
        return CheckOutput(rows=pd.concat(parts, ignore_index=True),
                           tables={"sanity.csv": pd.concat(tables, ignore_index=True)})

    def figures(self, folder) -> list[tuple[str, object]]:
        from avo_xai.viz.sanity_plot import sanity_figure

        trust = folder.csv("trust.csv")
        cascade = trust[(trust["check"] == self.name) & trust["metric"].isin(["spearman", "ssim"])]
        return [("sanity", sanity_figure(cascade, title="Cascading randomisation (head to conv1)"))] if len(cascade) else []

    def sections(self, folder) -> list[Section]:
        fig = figure_of(folder, "sanity", "Cascading randomisation: rank correlation and SSIM of |A| with the trained "
                                          "model's maps, as the layers are re-initialised from the head down to conv1 "
                                          "(Adebayo et al. 2018).")
        return [Section(self.title, figures=fig)] if fig else []


SANITY = register_check(SanityCheck())
