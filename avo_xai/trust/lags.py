"""Memory by frame: which earlier frames a recurrent model's estimate draws on.

For frame t the explained function runs the last K + 1 pairs of the window, (t-K-1, t-K) ...
(t-1, t), from the state before the first of them, and each pair is an input of its own (its two
images, copied, so that a frame shared by two consecutive pairs is credited to each through the
pair it enters by). Integrated gradients over all of them and the state jointly, from baseline
pairs and the state baseline of the memory check (``TrustSettings.memory_state_baseline``: zeros,
or the model's ``initial_state``), splits F(x) - F(all baselines) into lag 0 (the current pair),
lags 1..K (the pair (t-k-1, t-k)) and lag -1 (the older state); completeness says how exactly. For a
model whose context is a window (DeepVO-pytorch's) the lags stop at the window's start, whose
state is the initial one; a model without a state has nothing but lag 0 and is left out. A model
that offers a frozen step (avo-xai's own networks) is integrated on it, as the saliency engine and
the memory check are (:class:`~avo_xai.attribution.memory.FrozenJointPath`).
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import torch
from captum.attr import IntegratedGradients

from avo_xai._progress import tqdm
from avo_xai.attribution.baselines import baseline_images
from avo_xai.attribution.explained import ExplainedFunction, divisor_at_most, step_bytes, steps_per_batch
from avo_xai.attribution.memory import FrozenJointPath
from avo_xai.attribution.memory import state_baseline as state_baseline_of
from avo_xai.models.capabilities import frozen_step
from avo_xai.attribution.targets import resolve_target
from avo_xai.errors import NumericalError
from avo_xai.models.protocol import state_to
from avo_xai.report.html import Section, table
from avo_xai.stats.bootstrap import FrameStatistic, mean, model_intervals
from avo_xai.trust.base import CheckOutput, TrustCheck, TrustContext, register_check, rows
from avo_xai.trust.report import figure_of, interval_rows

#: the lags a run attributes unless --lags says otherwise
DEFAULT_LAGS = 8
STATE_LAG = -1  # the lag of the state before the window
LAG_COLUMNS = ["model", "frame", "lag", "attribution", "f_input", "f_baseline"]
#: frames whose per-lag maps are kept (evenly spaced over the range)
MAP_FRAMES = 3


def lag_window(context_spec, t: int, lags: int) -> int:
    """How many earlier pairs frame t's lags reach: ``lags``, less where the sequence or the
    model's window starts (the window of frame t begins at ``first_frame(t)``)."""
    first = context_spec.first_frame(t) if context_spec.kind == "window" else 0
    return max(0, min(lags, t - first - 1))


def attribute_lags(ctx: TrustContext, t: int, lags: int, steps: int, internal_batch: int | None = None,
                   state_baseline: str | None = None, frozen: bool = True):
    """The lag attributions of frame t: a dict lag -> attribution sum (lags 0..k and -1), F(x),
    F(baseline), and the per-lag maps (k + 1, 6, H, W) of the pairs, current pair first.
    ``state_baseline``: where the older state's path starts, ``"zero"`` or ``"start"`` (default:
    the memory check's, ``ctx.trust.memory_state_baseline``); the reference goes to zeros.
    ``frozen``: on the model's frozen step where it offers one (False: the generic route)."""
    model = ctx.model
    k = lag_window(model.context, t, lags)
    first = t - k  # the last frame of the window's first pair
    device = ctx.device
    target = resolve_target(ctx.settings.target, getattr(ctx.card, "target_cov", None))
    reference = ctx.context.reference_before(first)
    t_star = None if ctx.T_star is None else ctx.T_star[t]
    state = state_to(ctx.context.state_before(first), device)
    fn = ExplainedFunction(model, target, state=state, reference=None if reference is None else reference.to(device),
                           t_star=None if t_star is None else t_star.to(device), steps=k + 1, separate_pairs=True,
                           anchor=True)
    images, baselines = [], []
    for j in range(first, t + 1):  # pairs (j-1, j), oldest first
        prev, cur = ctx.images(j)
        bp, bc = baseline_images(ctx.settings.baseline, ctx.stack, j, ctx.settings.seed)
        images += [prev.to(device), cur.to(device)]
        baselines += [bp.to(device), bc.to(device)]
    memory = fn.memory()
    pair = torch.cat([model.preprocess(images[0]), model.preprocess(images[1])], dim=1)
    kind = state_baseline or getattr(ctx.trust, "memory_state_baseline", "zero")
    base_state = state_baseline_of(model, kind, state, pair, ctx.name)
    base_memory = base_state + tuple(torch.zeros_like(m) for m in memory[len(base_state):])
    if frozen and memory and FrozenJointPath.available(model, reference):
        path = FrozenJointPath(frozen_step(model), target)  # a copy per frame: little beside the frame's IG
        stems = [path.stem(model, images[2 * i], images[2 * i + 1]) for i in range(k + 1)]
        base_stems = [path.stem(model, baselines[2 * i], baselines[2 * i + 1]) for i in range(k + 1)]
        zs, base_zs = [z for _, z in stems], [z for _, z in base_stems]
        t_star = fn.t_star
        f_x, f_b = path.value(zs, memory, t_star), path.value(base_zs, base_memory, t_star)
        batch = steps_per_batch(path.bytes_per_step(tuple(pair.shape[-2:]), k + 1, device), device, internal_batch)
        pairs, state_attrs = path.attribute([p for p, _ in stems], [b for b, _ in base_stems], zs, base_zs, memory,
                                            base_memory, t_star, steps, batch)
        pairs = [p[0] for p in pairs]
        attrs = pairs + state_attrs
    else:
        f_x = fn.value(*images, *memory)
        f_b = fn.value(*baselines, *base_memory)
        batch = divisor_at_most(steps, steps_per_batch((k + 1) * step_bytes(model, pair, state), device, internal_batch))
        attrs = IntegratedGradients(fn).attribute(tuple(images + list(memory)),
                                                  baselines=tuple(baselines + list(base_memory)),
                                                  n_steps=steps, method="gausslegendre", internal_batch_size=batch)
        attrs = [a.detach().double().cpu() for a in attrs]
        pairs = [torch.cat([attrs[2 * i], attrs[2 * i + 1]], dim=1)[0] for i in range(k + 1)]  # oldest first
        state_attrs = attrs[2 * (k + 1):]
    if not all(torch.isfinite(a).all() for a in attrs):
        raise NumericalError(f"{ctx.name}: the lag attribution of frame {t} holds NaN; try another baseline or target")
    sums = {k - i: float(p.sum()) for i, p in enumerate(pairs)}
    sums[STATE_LAG] = float(sum(a.sum() for a in state_attrs)) if memory else 0.0
    maps = torch.stack(pairs[::-1]).float().numpy()  # lag 0 first
    return sums, f_x, f_b, maps


class LagCheck(TrustCheck):
    """The lag profile of every recurrent model over the range (``--lags K``)."""

    name, title = "lags", "Memory by frame: the lag profile"
    files = ("lags.csv", "lags_summary.csv", "lag_maps.npz")

    def enabled(self, trust) -> bool:
        return int(getattr(trust, "lags", 0)) > 0

    def run(self, ctx: TrustContext) -> CheckOutput:
        if ctx.model.context.kind == "none":
            return CheckOutput()
        lags, steps, kind = int(ctx.trust.lags), ctx.settings.steps, ctx.trust.memory_state_baseline
        shown = set(ctx.spaced(MAP_FRAMES))
        out, maps = [], {}
        t0 = time.perf_counter()
        for t in tqdm(ctx.frames, desc=f"lags {ctx.name}", unit="frame", disable=not ctx.progress, leave=False):
            sums, f_x, f_b, lag_maps = attribute_lags(ctx, t, lags, steps, ctx.settings.internal_batch, kind)
            out += [{"model": ctx.name, "frame": t, "lag": lag, "attribution": v, "f_input": f_x, "f_baseline": f_b}
                    for lag, v in sorted(sums.items())]
            if t in shown:
                maps[t] = lag_maps
        table_ = pd.DataFrame(out, columns=LAG_COLUMNS)
        arrays = {"lag_maps.npz": {f"{ctx.name}|{t}": m for t, m in maps.items()}} if maps else {}
        gap = table_.groupby("frame").first()
        total = table_.groupby("frame")["attribution"].sum()
        completeness = (total - (gap["f_input"] - gap["f_baseline"])).abs() / (gap["f_input"] - gap["f_baseline"]).abs()
        found = CheckOutput(rows=pd.concat(
            [rows(ctx.name, "ig", self.name, "completeness_median", "", float(completeness.median())),
             rows(ctx.name, "ig", self.name, "seconds_per_frame", "", (time.perf_counter() - t0) / len(ctx.frames))]
            + [rows(ctx.name, "ig", self.name, "share", str(lag), float(v))
               for lag, v in _mean_shares(table_).items()], ignore_index=True),
            tables={"lags.csv": table_}, arrays=arrays)
        return found

    def combine(self, tables, trust) -> dict[str, pd.DataFrame]:
        t = tables.get("lags.csv")
        if t is None or not len(t):
            return {}
        wide = shares_by_lag(t)
        stats = {f"lag {lag}": FrameStatistic((f"lag_{lag}",), mean) for lag in sorted(t["lag"].unique())}
        summary = model_intervals(wide, stats, seed=trust.seed)
        return {"lags_summary.csv": summary, "intervals.csv": interval_rows(self.name, summary)}

    def figures(self, folder) -> list[tuple[str, object]]:
        from avo_xai.viz.lag_plot import lag_maps_figure, lag_profile

        summary = folder.csv("lags_summary.csv", required=False)
        out = [("lags", lag_profile(summary))] if summary is not None and len(summary) else []
        path = folder / "lag_maps.npz"
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                maps = {key.replace("|", ", frame "): z[key] for key in sorted(z.files, key=lambda k: (k.split("|")[0],
                                                                                                int(k.split("|")[1])))}
            if maps:
                out.append(("lag_maps", lag_maps_figure(maps)))
        return out

    def sections(self, folder) -> list[Section]:
        summary = folder.csv("lags_summary.csv", required=False)
        if summary is None:
            return []
        trust = folder.csv("trust.csv")
        comp = trust[(trust["check"] == self.name) & (trust["metric"] == "completeness_median")]
        notes = [f"{r['model']}: completeness median {r['value']:.3g}" for _, r in comp.iterrows()]
        start = folder.manifest.get("parameters", {}).get("trust_lags_state_baseline", "zero")
        state = "the model's initial state" if start == "start" else "a zero state"
        return [Section(self.title, notes=notes, text=[
            "Integrated gradients over the last pairs of the window and the state before them jointly (each pair "
            f"an input of its own), from baseline pairs and {state}: each frame's F(x) - F(baseline) splits "
            "into lag 0 (the current pair), lag k (the pair k steps back) and lag -1 (the state before the "
            "window). The shares are of that difference, mean over frames with their intervals."],
            tables=[table(summary, index=False)],
            figures=figure_of(folder, "lags", "the share of each lag, mean over frames with 95 % intervals")
            + figure_of(folder, "lag_maps", "|attribution| of each lag's pair (both frames) for a few frames"))]


def _mean_shares(t: pd.DataFrame) -> dict[int, float]:
    wide = shares_by_lag(t)
    return {int(c.removeprefix("lag_")): float(wide[c].mean()) for c in wide.columns if c.startswith("lag_")}


def shares_by_lag(t: pd.DataFrame) -> pd.DataFrame:
    """One row per model and frame: each lag's share of F(x) - F(baseline) (``lag_K`` columns)."""
    gap = (t["f_input"] - t["f_baseline"]).where(lambda g: g.abs() > 1e-12)
    t = t.assign(share=t["attribution"] / gap)
    wide = t.pivot_table(index=["model", "frame"], columns="lag", values="share", sort=False).reset_index()
    wide.columns = [c if isinstance(c, str) else f"lag_{int(c)}" for c in wide.columns]
    return wide


LAGS = register_check(LagCheck())
