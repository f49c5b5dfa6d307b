"""Can a saliency map be trusted? The trust checks (:mod:`avo_xai.trust`, one plug-in each) of
several models and methods over one frame range: coverage, whether the model looks at its
frames, whether the maps follow the model (cascading randomisation), whether they are faithful
(deletion and insertion curves, ROAD, infidelity), how much came from memory, each with a
block-bootstrap interval.

The result is a bundle (``trust.csv`` in a long layout: model, method, check, metric, stage,
value; each check's per-frame tables; ``intervals.csv`` with every interval; figures) that
``avo-xai report --from`` re-renders.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

import avo_xai.trust  # noqa: F401  (registers the built-in checks)
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.attribution.result import AttributionResult
from avo_xai.inference.frames import FrameStack
from avo_xai.report.folder import Layout, ResultFolder
from avo_xai.report.html import Section
from avo_xai.report.writer import ResultWriter
from avo_xai.results import ResultKind, register_kind
from avo_xai.trust.base import TRUST_COLUMNS, TrustContext, TrustSettings, active_checks
from avo_xai.trust.report import INTERVAL_COLUMNS, INTERVALS_FILE, trust_figures, trust_sections


@dataclass
class TrustResult:
    """Everything the trust checks found: ``rows`` of ``trust.csv`` and each check's tables (file
    name -> table, every model's rows in one), with the attributions the checks judged."""

    seq: str
    frames: range
    settings: AttributionSettings
    trust: TrustSettings
    attributions: dict[tuple[str, str], AttributionResult] = field(default_factory=dict)
    rows: list[pd.DataFrame] = field(default_factory=list)
    tables: dict[str, list[pd.DataFrame]] = field(default_factory=dict)
    arrays: dict[str, dict] = field(default_factory=dict)
    checkpoints: dict = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def models(self) -> list[str]:
        return list(self.checkpoints)

    def table(self) -> pd.DataFrame:
        """The long ``trust.csv`` layout: model, method, check, metric, stage, value."""
        parts = [r for r in self.rows if len(r)]
        return pd.concat(parts, ignore_index=True)[TRUST_COLUMNS] if parts else pd.DataFrame(columns=TRUST_COLUMNS)

    def merged(self) -> dict[str, pd.DataFrame]:
        """Each check's tables with every model's rows in one."""
        return {name: pd.concat(parts, ignore_index=True) for name, parts in self.tables.items() if parts}

    def files(self) -> dict[str, pd.DataFrame]:
        """Every table of the bundle: the checks' own and what each adds from all models together."""
        merged = self.merged()
        intervals = []
        for check in active_checks(self.trust):
            for name, df in check.combine(merged, self.trust).items():
                if name == INTERVALS_FILE:
                    intervals.append(df)
                else:
                    merged[name] = df
        if intervals:
            merged[INTERVALS_FILE] = pd.concat([d for d in intervals if len(d)] or [pd.DataFrame(columns=INTERVAL_COLUMNS)],
                                               ignore_index=True)
        return merged

    def coverage(self) -> pd.DataFrame:
        return self.merged().get("coverage.csv", pd.DataFrame())


def _ground_truth(sequence, frames: range, settings: AttributionSettings):
    if settings.target_name == "loss" and sequence.has_ground_truth:
        rel = sequence.relative_poses()
        return {t: torch.as_tensor(rel[t - 1], dtype=torch.float32)[None] for t in frames}
    return None


def run_trust(models: dict, sequence, frames: range, settings: AttributionSettings = AttributionSettings(),
              trust: TrustSettings = TrustSettings(), labels=None, cache=None,
              progress: bool = True) -> TrustResult:
    """The trust checks of every model (name -> (model, checkpoint or card)) and method over
    ``frames`` of ``sequence`` (context from frame 0)."""
    checks = active_checks(trust)
    out = TrustResult(seq=sequence.seq, frames=frames, settings=settings, trust=trust,
                      checkpoints={n: c for n, (_, c) in models.items()})
    T_star = _ground_truth(sequence, frames, settings)
    stacks: dict[tuple[int, int], FrameStack] = {}
    for name, (model, ckpt) in models.items():
        t0 = time.perf_counter()
        size = tuple(ckpt.input_size)
        if size not in stacks:
            stacks[size] = FrameStack.load(sequence, range(frames.stop), size, progress)
        stack = stacks[size]
        context, attributions = None, {}
        for method in trust.methods:
            engine = SequenceExplainer(model, ckpt, settings, name=name, method=method, labels=labels)
            context = context or engine.context(stack)
            result = engine.explain(stack, frames, context=context, T_star=T_star, cache=cache, progress=progress)
            attributions[result.method] = result
            out.attributions[(name, result.method)] = result
        if context is None:
            from avo_xai.inference.recurrent import run_context

            context = run_context(model, stack)
        ctx = TrustContext(name=name, model=model, card=ckpt, stack=stack, frames=frames, settings=settings,
                           trust=trust, context=context, attributions=attributions, T_star=T_star, labels=labels,
                           cache=cache, progress=progress)
        for check in checks:
            found = check.run(ctx)
            out.rows.append(found.rows)
            for file, df in found.tables.items():
                out.tables.setdefault(file, []).append(df)
            for file, named in found.arrays.items():
                out.arrays.setdefault(file, {}).update(named)
        out.seconds[name] = time.perf_counter() - t0
    return out


# -- the result folder ------------------------------------------------------------------------------
def report_sections(folder: ResultFolder, layout: Layout) -> list[Section]:
    """The report sections of a trust result folder, from its files alone."""
    return [*trust_sections(folder, layout.compact), folder.provenance()]


_DIFFERENCES = (("model_a", "model_b", "statistic", "difference", "ci_low", "ci_high"), ("difference", "ci_low", "ci_high"))
KIND = register_kind(ResultKind(
    name="trust", sections=report_sections, figures=lambda folder: trust_figures(folder), figure_dpi=120,
    tables={"trust.csv": (tuple(TRUST_COLUMNS), ()), "memory_differences.csv": _DIFFERENCES,
            INTERVALS_FILE: (tuple(INTERVAL_COLUMNS), ("estimate",))},
    title=lambda m: f"Trust: sequence {m['parameters']['seq']}, frames {m['parameters']['frames']}"))


def write_trust(result: TrustResult, out, source) -> Path:
    """The trust result folder: trust.csv, each check's tables, intervals, figures, manifest, report."""
    import warnings

    params = {"seq": result.seq, "frames": f"{result.frames.start}:{result.frames.stop}",
              **result.settings.to_dict(), **{f"trust_{k}": v for k, v in result.trust.to_dict().items()}}
    with warnings.catch_warnings(), ResultWriter(
            KIND, out, params, checkpoints=result.checkpoints, subtitle=f"{', '.join(result.models)} on {source.label}",
            data={"source": source.label, "root": str(source.root)}) as w:
        warnings.simplefilter("ignore", RuntimeWarning)  # means of all-NaN ROAD points in the figures
        w.table("trust.csv", result.table())
        for name, df in result.files().items():
            w.table(name, df)
        for name, named in result.arrays.items():
            np.savez_compressed(w.path(name), **named)
        extras = {f"{m}/{me}": r.extras for (m, me), r in result.attributions.items() if r.extras}
        w.extra(models=result.models, methods=list(dict.fromkeys(me for _, me in result.attributions)),
                checks=[c.name for c in active_checks(result.trust)],
                seconds={k: round(v, 1) for k, v in result.seconds.items()}, method_extras=extras)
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
        for attr in ("attributions", "checkpoints", "seconds"):
            getattr(out, attr).update(getattr(p, attr))
        out.rows += p.rows
        for name, dfs in p.tables.items():
            out.tables.setdefault(name, []).extend(dfs)
        for name, named in p.arrays.items():
            out.arrays.setdefault(name, {}).update(named)
    return out


def run_trust_distributed(runner, models: dict, sequence, frames: range, settings: AttributionSettings = AttributionSettings(),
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
