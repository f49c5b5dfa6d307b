"""Can a saliency map be trusted? The trust checks of several models and methods over one
frame range: how much of the output the attribution covers, how much came from memory, whether
the maps follow the model (cascading randomisation), whether they are faithful (deletion and
insertion curves, ROAD, infidelity, sensitivity), each with a block-bootstrap interval.

The result is a bundle (``trust.csv`` in a long layout: model, method, check, metric, stage,
value; per-frame tables; figures) that ``avo-xai report --from`` re-renders.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pandas as pd
import torch

from avo_xai._progress import tqdm
from avo_xai.attribution.baselines import baseline_images, baseline_name
from avo_xai.attribution.engine import IGSettings, SequenceExplainer
from avo_xai.attribution.methods import method_name
from avo_xai.attribution.result import AttributionResult
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import RecurrentContext
from avo_xai.attribution.targets import resolve_target
from avo_xai.models.protocol import device_of, state_to
from avo_xai.trust.faithfulness import FaithfulnessCurves, faithfulness_of_frame, infidelity, pair_forward
from avo_xai.trust.sanity import SanityResult, cascading_randomisation

TRUST_COLUMNS = ["model", "method", "check", "metric", "stage", "value"]


@dataclass(frozen=True)
class TrustSettings:
    """What the trust checks run. Frames for the costly checks (the randomisation cascade, ROAD,
    infidelity) are every ``*_every``-th frame of the range; the rest run on every frame."""

    methods: tuple = ("ig", "saliency", "input_x_gradient")
    sanity: bool = True
    sanity_frames: int = 5  # evenly spaced over the range
    sanity_steps: int = 16  # IG steps of the randomised models (maps agree with 50 to about 0.01)
    faithfulness: bool = True
    patch: int = 16
    curve_steps: int = 20
    n_random: int = 5
    road_every: int = 5
    infidelity_every: int = 5
    memory: bool = True
    memory_state_baseline: str = "zero"
    seed: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["methods"] = [method_name(m) for m in self.methods]
        return d


@dataclass
class TrustResult:
    """Everything the trust checks found, per model and method."""

    seq: str
    frames: range
    settings: IGSettings
    trust: TrustSettings
    attributions: dict[tuple[str, str], AttributionResult] = field(default_factory=dict)
    curves: dict[tuple[str, str], list[FaithfulnessCurves]] = field(default_factory=dict)
    faithfulness: pd.DataFrame = field(default_factory=pd.DataFrame)  # model, method, frame, kind, order, replacement, auc
    scores: pd.DataFrame = field(default_factory=pd.DataFrame)  # model, method, frame, infidelity
    sanity: dict[tuple[str, str], SanityResult] = field(default_factory=dict)
    memory: dict[str, object] = field(default_factory=dict)  # model -> MemoryResult
    checkpoints: dict = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def models(self) -> list[str]:
        return list(dict.fromkeys(m for m, _ in self.attributions))

    def coverage(self) -> pd.DataFrame:
        """Per model, method and frame: F(x), F(baseline), the share of F(x) the attribution
        covers, and the completeness error (methods with that property)."""
        return pd.concat([r.completeness_table() for r in self.attributions.values()], ignore_index=True)

    def table(self) -> pd.DataFrame:
        """The long ``trust.csv`` layout: model, method, check, metric, stage, value."""
        parts = []
        cov = self.coverage()
        for (model, method), g in cov.groupby(["model", "method"], sort=False):
            parts.append(_rows(model, method, "coverage", "covered_share", "", float(g["covered_share"].mean())))
            if g["completeness"].notna().any():
                parts.append(_rows(model, method, "coverage", "completeness_median", "",
                                   float(g["completeness"].median())))
        for (model, method), result in self.sanity.items():
            parts.append(result.to_frame(model, method))
            parts.append(_rows(model, method, "cascading_randomisation", "flagged", "", float(result.flagged())))
        if len(self.faithfulness):
            means = self.faithfulness.groupby(["model", "method", "kind", "order", "replacement"], sort=False)["auc"]
            for (model, method, kind, order, repl), v in means.mean().items():
                parts.append(_rows(model, method, kind, f"auc_{order}", repl, float(v)))
        if len(self.scores):
            for (model, method), g in self.scores.groupby(["model", "method"], sort=False):
                parts.append(_rows(model, method, "infidelity", "infidelity", "", float(g["infidelity"].mean())))
        for model, mem in self.memory.items():
            t = mem.table()
            for metric in ("pair_share", "memory_share"):
                parts.append(_rows(model, "ig", "memory", metric, self.trust.memory_state_baseline,
                                   float(t[metric].mean())))
        return pd.concat(parts, ignore_index=True)[TRUST_COLUMNS] if parts else pd.DataFrame(columns=TRUST_COLUMNS)


def _rows(model, method, check, metric, stage, value) -> pd.DataFrame:
    return pd.DataFrame([{"model": model, "method": method, "check": check, "metric": metric, "stage": stage,
                          "value": value}])


class _ImageBaselines:
    """The settings' baseline as both images of frame t in [0, 1] (memory attribution)."""

    def __init__(self, baseline, seed: int) -> None:
        self.baseline, self.seed = baseline, seed
        self.name = baseline_name(baseline) or "custom"

    def __call__(self, stack: FrameStack, t: int):
        return baseline_images(self.baseline, stack, t, self.seed)


def _spaced(frames: range, n: int) -> range:
    """About ``n`` evenly spaced frames of ``frames``, as a range (the engine takes ranges)."""
    step = max(1, len(frames) // max(n, 1))
    return range(frames.start, frames.stop, step)[:n]


def _images(stack: FrameStack, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    images = stack.images(t - 1, t + 1)
    return images[0:1], images[1:2]


def faithfulness_of_result(model, result: AttributionResult, stack: FrameStack, context: RecurrentContext,
                           settings: IGSettings, trust: TrustSettings, T_star=None, target_cov=None,
                           progress: bool = False) -> tuple[list[FaithfulnessCurves], pd.DataFrame]:
    """Deletion / insertion curves of every frame of ``result`` (plain replacement on every
    frame, ROAD on every ``road_every``-th) and the infidelity of every ``infidelity_every``-th."""
    curves, scores = [], []
    by = "signed" if result.signed else "abs"
    for k, fa in enumerate(tqdm(result.frames, desc=f"faithfulness {result.model} {result.method}", unit="frame",
                                disable=not progress, leave=False)):
        t = fa.frame
        reference = context.reference_before(t)
        t_star = None if T_star is None else T_star[t]
        forward = pair_forward(model, resolve_target(settings.target, target_cov), reference=reference, t_star=t_star,
                               state=state_to(context.state_before(t), device_of(model)))
        prev, cur = _images(stack, t)
        bp, bc = baseline_images(settings.baseline, stack, t, settings.seed)
        replacements = ("plain", "road") if k % trust.road_every == 0 else ("plain",)
        curves.append(faithfulness_of_frame(forward, prev[0].numpy(), cur[0].numpy(), bp[0].numpy(), bc[0].numpy(),
                                            fa.prev, fa.cur, frame=t, patch=trust.patch, steps=trust.curve_steps,
                                            replacements=replacements, by=by, n_random=trust.n_random,
                                            seed=trust.seed + t))
        if k % trust.infidelity_every == 0:
            value = infidelity(forward, (prev, cur), (torch.from_numpy(fa.prev)[None], torch.from_numpy(fa.cur)[None]),
                               seed=trust.seed + t)
            scores.append({"model": result.model, "method": result.method, "frame": t, "infidelity": float(value)})
    return curves, pd.DataFrame(scores, columns=["model", "method", "frame", "infidelity"])


def run_trust(models: dict, sequence, frames: range, settings: IGSettings = IGSettings(),
              trust: TrustSettings = TrustSettings(), labels=None, cache=None,
              progress: bool = True) -> TrustResult:
    """The trust checks of every model (name -> (model, checkpoint or card)) and method over
    ``frames`` of ``sequence`` (context from frame 0)."""
    from avo_xai.attribution.memory import MemoryAttribution

    out = TrustResult(seq=sequence.seq, frames=frames, settings=settings, trust=trust,
                      checkpoints={n: c for n, (_, c) in models.items()})
    T_star = None
    if settings.target_name == "loss" and sequence.has_ground_truth:
        rel = sequence.relative_poses()
        T_star = {t: torch.as_tensor(rel[t - 1], dtype=torch.float32)[None] for t in frames}
    stacks: dict[tuple[int, int], FrameStack] = {}
    auc_parts, score_parts = [], []
    for name, (model, ckpt) in models.items():
        t0 = time.perf_counter()
        size = tuple(ckpt.input_size)
        if size not in stacks:
            stacks[size] = FrameStack.load(sequence, range(frames.stop), size, progress)
        stack = stacks[size]
        context = None
        for method in trust.methods:
            engine = SequenceExplainer(model, ckpt, settings, name=name, method=method, labels=labels)
            context = context or engine.context(stack)
            result = engine.explain(stack, frames, context=context, T_star=T_star, cache=cache, progress=progress)
            key = (name, result.method)
            out.attributions[key] = result
            if trust.faithfulness:
                curves, scores = faithfulness_of_result(model, result, stack, context, settings, trust, T_star,
                                                        ckpt.target_cov, progress)
                out.curves[key] = curves
                auc_parts.append(pd.concat([c.auc_table(model=name, method=result.method) for c in curves],
                                           ignore_index=True))
                score_parts.append(scores)
            if trust.sanity and isinstance(model, torch.nn.Module):
                quiet = IGSettings(**{**{k: getattr(settings, k) for k in settings.__dataclass_fields__},
                                      "steps": trust.sanity_steps, "tolerance": None, "warn_above": float("inf")})
                chosen = _spaced(frames, trust.sanity_frames)

                def explain(m, method=method):
                    e = SequenceExplainer(m, ckpt, quiet, name=name, method=method, labels=labels)
                    return e.explain(stack, chosen, T_star=T_star, progress=False).saliency_stack()

                out.sanity[key] = cascading_randomisation(model, explain, seed=trust.seed, keep_maps=False)
        if trust.memory:
            mem = MemoryAttribution(model, ckpt, target=settings.target, steps=settings.steps,
                                    state_baseline=trust.memory_state_baseline, seed=settings.seed, name=name,
                                    baselines=_ImageBaselines(settings.baseline, settings.seed))
            out.memory[name] = mem.explain(stack, frames, context=context, T_star=T_star, progress=progress)
        out.seconds[name] = time.perf_counter() - t0
    if auc_parts:
        out.faithfulness = pd.concat(auc_parts, ignore_index=True)
        out.scores = pd.concat(score_parts, ignore_index=True)
    return out


def memory_table(result: TrustResult) -> pd.DataFrame:
    return pd.concat([m.table() for m in result.memory.values()], ignore_index=True) if result.memory else pd.DataFrame()


def write_trust(result: TrustResult, out, source) -> Path:
    """The trust result folder: trust.csv, per-frame tables, intervals, figures, manifest, report."""
    import warnings

    from avo_xai._fs import atomic_dir
    from avo_xai.analyses.intervals import FrameStatistic, auc_differences, frame_differences, mean, model_intervals
    from avo_xai.report.html import figure_to_png, render_report
    from avo_xai.report.sections import sections
    from avo_xai.report.trust_sections import trust_figures
    from avo_xai.results import build_manifest, checkpoint_record, write_manifest

    with atomic_dir(out) as tmp:
        result.table().to_csv(tmp / "trust.csv", index=False)
        result.coverage().to_csv(tmp / "coverage.csv", index=False)
        if len(result.faithfulness):
            result.faithfulness.to_csv(tmp / "faithfulness_auc.csv", index=False)
            comparison = auc_differences(result.faithfulness, seed=result.trust.seed)
            comparison.means.to_csv(tmp / "faithfulness_means.csv", index=False)
            comparison.orders.to_csv(tmp / "faithfulness_vs_random.csv", index=False)
            comparison.models.to_csv(tmp / "faithfulness_differences.csv", index=False)
            pd.concat([c.curve_table(model=m, method=me) for (m, me), cs in result.curves.items() for c in cs],
                      ignore_index=True).to_csv(tmp / "faithfulness_curves.csv", index=False)
            result.scores.to_csv(tmp / "infidelity.csv", index=False)
        if result.sanity:
            pd.concat([r.table.assign(model=m, method=me) for (m, me), r in result.sanity.items()],
                      ignore_index=True).to_csv(tmp / "sanity.csv", index=False)
        if result.memory:
            mem = memory_table(result)
            mem.to_csv(tmp / "memory.csv", index=False)
            stats = {"memory_share": FrameStatistic(("memory_share",), mean),
                     "pair_share": FrameStatistic(("pair_share",), mean)}
            model_intervals(mem, stats, seed=result.trust.seed).to_csv(tmp / "memory_summary.csv", index=False)
            frame_differences(mem, stats, seed=result.trust.seed).to_csv(tmp / "memory_differences.csv", index=False)
        params = {"seq": result.seq, "frames": f"{result.frames.start}:{result.frames.stop}",
                  **result.settings.to_dict(), **{f"trust_{k}": v for k, v in result.trust.to_dict().items()}}
        extras = {f"{m}/{me}": r.extras for (m, me), r in result.attributions.items() if r.extras}
        write_manifest(tmp, build_manifest(
            "trust", params, checkpoints={n: checkpoint_record(c) for n, c in result.checkpoints.items()},
            data={"source": source.label, "root": str(source.root)},
            extra={"models": result.models, "methods": list(dict.fromkeys(me for _, me in result.attributions)),
                   "seconds": {k: round(v, 1) for k, v in result.seconds.items()}, "method_extras": extras}))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # means of all-NaN ROAD points
            for name, fig in trust_figures(tmp):
                (tmp / f"{name}.png").write_bytes(figure_to_png(fig, dpi=120))
        render_report(tmp / "report.html", f"Trust: sequence {result.seq}, frames "
                      f"{result.frames.start}:{result.frames.stop}", sections(tmp),
                      subtitle=f"{', '.join(result.models)} on {source.label}")
    return Path(out)


def _trust_task(model, ckpt, name, data_root, seq, camera, frames, settings, trust, labels, cache_root, device):
    """The trust checks of one model (a runner task: a worker process or a cluster node)."""
    from avo_xai.attribution.cache import AttributionCache
    from avo_xai.data.kitti import KittiOdometry

    if device is not None:
        model = model.to(device)
    sequence = KittiOdometry(data_root).sequence(seq, camera=camera)
    cache = AttributionCache(cache_root) if cache_root is not None else None
    return run_trust({name: (model, ckpt)}, sequence, frames, settings, trust, labels=labels, cache=cache,
                     progress=False)


def merge_trust(parts: list[TrustResult], order: list[str]) -> TrustResult:
    """One result of the per-model results of :func:`run_trust_distributed`, models in ``order``."""
    parts = sorted(parts, key=lambda r: order.index(next(iter(r.checkpoints))))
    out = TrustResult(seq=parts[0].seq, frames=parts[0].frames, settings=parts[0].settings, trust=parts[0].trust)
    for p in parts:
        for attr in ("attributions", "curves", "sanity", "memory", "checkpoints", "seconds"):
            getattr(out, attr).update(getattr(p, attr))
    frames_ = [p.faithfulness for p in parts if len(p.faithfulness)]
    scores = [p.scores for p in parts if len(p.scores)]
    if frames_:
        out.faithfulness = pd.concat(frames_, ignore_index=True)
        out.scores = pd.concat(scores, ignore_index=True)
    return out


def run_trust_distributed(runner, models: dict, sequence, frames: range, settings: IGSettings = IGSettings(),
                          trust: TrustSettings = TrustSettings(), labels=None, cache=None,
                          device: str | None = None) -> TrustResult:
    """:func:`run_trust` with one task per model on ``runner`` (:mod:`avo_xai.cluster`); the
    checks of each model are those of the serial run."""
    from avo_xai.attribution.shards import light_checkpoint

    args = [(runner.share(model), light_checkpoint(ckpt), name, str(sequence.dataset.root), sequence.seq,
             sequence.camera, frames, settings, trust, labels, None if cache is None else str(cache.root), device)
            for name, (model, ckpt) in models.items()]
    parts = list(runner.map(_trust_task, args, weights=[len(frames)] * len(args),
                            desc=f"trust seq {sequence.seq} ({runner.workers} workers)"))
    merged = merge_trust(parts, list(models))
    merged.checkpoints = {n: c for n, (_, c) in models.items()}  # the records with their paths
    return merged
