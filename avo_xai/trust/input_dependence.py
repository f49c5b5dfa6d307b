"""Does the model look? Its estimate for edited pairs with the real recurrent state held.

A VO network that reads motion from its pair gives about zero motion for a static pair (frame t
twice) and a black pair, and the inverse motion for the reversed pair (t, t-1). One that has
learned to predict the speed from its memory drives on at most of its speed whatever it is
shown, and a saliency map of it explains a small residue on top of what it remembers. The
probes hold the state that the engine holds when it explains frame t (the state of the real
sequence before the step), so that they measure the function the maps explain; two more
probes keep the real pair and swap the state (a distant frame's, or the initial one), which
says how much the memory contributes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import RecurrentContext
from avo_xai.models.protocol import VOModel, device_of
from avo_xai.report.html import Section
from avo_xai.report.html import table as table_html
from avo_xai.stats.bootstrap import FrameStatistic, frame_differences, model_intervals, ratio_of_means
from avo_xai.trust.base import CheckOutput, TrustCheck, TrustContext, register_check, rows
from avo_xai.trust.report import figure_of, interval_rows

#: the probes, in the order of the table's columns
PAIR_PROBES = ("real", "static", "black", "reversed")
STATE_PROBES = ("distant_state", "initial_state")
#: a model whose static or black pair keeps more than this share of its real translation is flagged
LOOK_THRESHOLD = 0.10
#: how far (in frames) the state of the distant-state probe lies from the frame it is used at
DISTANT_FRAMES = 20
#: frames a saliency run probes (evenly spaced over its range)
PROBE_FRAMES = 25


@dataclass(frozen=True)
class ProbeRow:
    frame: int
    probe: str
    xi: np.ndarray
    state_frame: int | None


def _distant_frame(frame: int, first: int, last: int, distance: int) -> int | None:
    """A frame ``distance`` before ``frame`` (else after it) inside first..last, or None."""
    for cand in (frame - distance, frame + distance):
        if first <= cand <= last:
            return cand
    return None


def probe_frames(model: VOModel, stack: FrameStack, context: RecurrentContext, frames: list[int],
                 distance: int = DISTANT_FRAMES) -> pd.DataFrame:
    """One row per (frame, probe): the estimate xi and its translation norm, forward (tz) and
    rotation norm, for the pair probes of :data:`PAIR_PROBES` and, for a model with a state,
    the real pair with the state of a distant frame or the initial state."""
    device = device_of(model)
    stateful = model.context.kind != "none"
    first, last = context.first_frame + 1, context.first_frame + len(context.xi)
    rows: list[ProbeRow] = []
    with torch.no_grad():
        for t in frames:
            k = stack.frames.index(t)
            images = stack.images(k - 1, k + 1).to(device)  # frames t-1, t in [0, 1]
            prev, cur = model.preprocess(images[:1]), model.preprocess(images[1:])
            black = model.preprocess(torch.zeros_like(images[:1]))
            pairs = {"real": torch.cat([prev, cur], 1), "static": torch.cat([cur, cur], 1),
                     "black": torch.cat([black, black], 1), "reversed": torch.cat([cur, prev], 1)}
            state = context.state_before(t) if stateful else None
            reference = context.reference_before(t)
            for name, pair in pairs.items():
                native, _ = model.step(pair, state)
                rows.append(ProbeRow(t, name, model.to_xi(native, reference)[0].double().cpu().numpy(), None))
            if not stateful:
                continue
            other = _distant_frame(t, first, last, distance)
            if other is not None:
                native, _ = model.step(pairs["real"], context.state_before(other))
                rows.append(ProbeRow(t, "distant_state", model.to_xi(native, reference)[0].double().cpu().numpy(),
                                     other))
            native, _ = model.step(pairs["real"], model.initial_state(1, pairs["real"]))
            rows.append(ProbeRow(t, "initial_state", model.to_xi(native, None)[0].double().cpu().numpy(), None))
    table = pd.DataFrame({
        "frame": [r.frame for r in rows], "probe": [r.probe for r in rows],
        "state_frame": pd.array([r.state_frame for r in rows], dtype="Int64"),
        **{f"xi_{i}": [float(r.xi[i]) for r in rows] for i in range(6)},
    })
    xi = table[[f"xi_{i}" for i in range(6)]].to_numpy()
    table["trans_norm"] = np.linalg.norm(xi[:, :3], axis=1)
    table["tz"] = xi[:, 2]
    table["rot_norm"] = np.linalg.norm(xi[:, 3:], axis=1)
    real = table[table.probe == "real"].set_index("frame")
    table["trans_change"] = np.linalg.norm(
        xi[:, :3] - real.loc[table.frame, ["xi_0", "xi_1", "xi_2"]].to_numpy(), axis=1)
    return table


def summarise(table: pd.DataFrame) -> dict[str, float]:
    """Means over frames: translation norm per probe, the reversed pair's tz against the real
    one's, and the shares of the real translation that the static and black pairs keep."""
    by = table.groupby("probe")
    out = {f"{p}_trans_m": float(by.get_group(p).trans_norm.mean()) for p in by.groups}
    real = by.get_group("real")
    out["real_tz_m"] = float(real.tz.mean())
    out["reversed_tz_m"] = float(by.get_group("reversed").tz.mean())
    out["reversed_tz_ratio"] = out["reversed_tz_m"] / out["real_tz_m"] if out["real_tz_m"] else float("nan")
    for p in ("static", "black"):
        out[f"{p}_share"] = out[f"{p}_trans_m"] / out["real_trans_m"] if out["real_trans_m"] else float("nan")
    return out


def probe_models(models: dict, sequence, frames: range, max_frames: int = PROBE_FRAMES,
                 progress: bool = False) -> pd.DataFrame:
    """:func:`probe_frames` of every model (name -> (model, card)) on up to ``max_frames`` evenly
    spaced frames of ``frames``, one context pass each: what a saliency run shows beside its maps."""
    step = max(1, -(-len(frames) // max_frames))
    chosen = list(frames[::step])
    stacks: dict[tuple[int, int], FrameStack] = {}
    out = []
    for name, (model, _) in models.items():
        size = tuple(model.input_size)
        if size not in stacks:
            stacks[size] = FrameStack.load(sequence, range(0, chosen[-1] + 1), size, progress=progress)
        stack = stacks[size]
        from avo_xai.inference.recurrent import run_context

        table = probe_frames(model, stack, run_context(model, stack), chosen)
        table.insert(0, "model", name)
        out.append(table)
    return pd.concat(out, ignore_index=True)


def input_dependence_summary(model: VOModel, places: dict[str, tuple]) -> dict[str, dict[str, float]]:
    """The ratios of :func:`summarise` for each place (name -> (sequence, frames)), one context
    pass each: what a model card says about whether the model looks."""
    from avo_xai.inference.recurrent import run_context

    out = {}
    for where, (sequence, frames) in places.items():
        frames = sorted(frames)
        stack = FrameStack.load(sequence, range(frames[-1] + 1), tuple(model.input_size), progress=False)
        s = summarise(probe_frames(model, stack, run_context(model, stack), frames))
        out[where] = {k: round(float(s[k]), 4) for k in ("real_trans_m", "static_share", "black_share",
                                                         "reversed_tz_ratio")}
    return out


def flag_sentences(table: pd.DataFrame) -> list[str]:
    """One sentence for each model of a probe table whose static or black pair keeps more than
    :data:`LOOK_THRESHOLD` of its real translation."""
    out = []
    for name, g in table.groupby("model", sort=False):
        s = summarise(g)
        if max(s["static_share"], s["black_share"]) > LOOK_THRESHOLD:
            out.append(f"{name} does not look at its frames: with the state of the sequence held, a static pair "
                       f"keeps {100 * s['static_share']:.0f} % and a black pair {100 * s['black_share']:.0f} % of "
                       "its real translation, so its maps explain a residue on top of what it estimates without "
                       "looking")
    return out


def looks_section(folder) -> list[Section]:
    """The section a saliency report shows beside its maps: each model's input-dependence ratios
    on the probed frames, and whether it is flagged (nothing for a folder without the probes)."""
    table = folder.csv("input_dependence.csv", required=False)
    if table is None or not len(table):
        return []
    rows_ = []
    for name, g in table.groupby("model", sort=False):
        s = summarise(g)
        rows_.append({"model": name, "frames": int(g["frame"].nunique()), "real (m)": s["real_trans_m"],
                      "static pair keeps": s["static_share"], "black pair keeps": s["black_share"],
                      "reversed tz / real tz": s["reversed_tz_ratio"],
                      "looks": "no" if max(s["static_share"], s["black_share"]) > LOOK_THRESHOLD else "yes"})
    return [Section("Does the model look?", text=[
        "With the recurrent state of the sequence held (the state these maps hold), each model's translation for "
        "the real pair, for frame t twice (static), for two black frames and for the pair reversed; a model that "
        "reads motion from its pair gives about zero for the first two and the inverse motion for the third. "
        f"One whose static or black pair keeps more than {LOOK_THRESHOLD:.0%} of its real translation is flagged: "
        "its maps explain a residue on top of what it estimates without looking (avo-xai trust has the intervals)."],
        tables=[table_html(pd.DataFrame(rows_), index=False)])]


# -- the trust check ---------------------------------------------------------------------------------
def frame_table(table: pd.DataFrame) -> pd.DataFrame:
    """One row per frame of a probe table: the translations and forward motions the ratios use
    (real, static, black, reversed tz; the change of the real pair's translation with a distant
    or the initial state, where the model has a state)."""
    wide = table.pivot(index="frame", columns="probe", values="trans_norm")
    out = pd.DataFrame({"frame": wide.index, "real_trans": wide["real"].to_numpy(),
                        "static_trans": wide["static"].to_numpy(), "black_trans": wide["black"].to_numpy()})
    tz = table.pivot(index="frame", columns="probe", values="tz")
    out["real_tz"], out["reversed_tz"] = tz["real"].to_numpy(), tz["reversed"].to_numpy()
    change = table.pivot(index="frame", columns="probe", values="trans_change")
    for probe in STATE_PROBES:
        if probe in change:
            out[f"{probe}_change"] = change[probe].to_numpy()
    return out.reset_index(drop=True)


#: the ratios reported, each a ratio of means over frames (numerator, denominator)
RATIOS = {"static_share": ("static_trans", "real_trans"), "black_share": ("black_trans", "real_trans"),
          "reversed_tz_ratio": ("reversed_tz", "real_tz"),
          "distant_state_change": ("distant_state_change", "real_trans"),
          "initial_state_change": ("initial_state_change", "real_trans")}


class InputDependenceCheck(TrustCheck):
    """Does the model look? The probes of :func:`probe_frames` on every frame of the range."""

    name, title = "input_dependence", "Does the model look? Input dependence"
    files = ("input_dependence.csv", "input_dependence_summary.csv", "input_dependence_differences.csv")

    def enabled(self, trust) -> bool:
        return bool(getattr(trust, "input_dependence", True))

    def run(self, ctx: TrustContext) -> CheckOutput:
        table = probe_frames(ctx.model, ctx.stack, ctx.context, list(ctx.frames))
        table.insert(0, "model", ctx.name)
        wide = frame_table(table)
        parts = [rows(ctx.name, "-", self.name, name, "", float(wide[a].sum() / wide[b].sum()))
                 for name, (a, b) in RATIOS.items() if a in wide and wide[b].sum() != 0]
        shares = [float(wide[a].sum() / wide[b].sum()) for a, b in (RATIOS["static_share"], RATIOS["black_share"])]
        parts.append(rows(ctx.name, "-", self.name, "flagged", "", float(max(shares) > LOOK_THRESHOLD)))
        return CheckOutput(rows=pd.concat(parts, ignore_index=True), tables={"input_dependence.csv": table})

    def combine(self, tables, trust) -> dict[str, pd.DataFrame]:
        table = tables.get("input_dependence.csv")
        if table is None or not len(table):
            return {}
        wide = pd.concat([frame_table(g).assign(model=m) for m, g in table.groupby("model", sort=False)],
                         ignore_index=True)
        stats = {name: FrameStatistic(cols, ratio_of_means) for name, cols in RATIOS.items()
                 if all(c in wide and wide[c].notna().any() for c in cols)}
        summary = model_intervals(wide, stats, seed=trust.seed)
        diffs = frame_differences(wide, stats, seed=trust.seed)
        return {"input_dependence_summary.csv": summary, "input_dependence_differences.csv": diffs,
                "intervals.csv": interval_rows(self.name, summary, diffs)}

    def figures(self, folder) -> list[tuple[str, object]]:
        from avo_xai.viz.input_dependence_plot import input_dependence_figure

        summary = folder.csv("input_dependence_summary.csv", required=False)
        return [("input_dependence", input_dependence_figure(summary, LOOK_THRESHOLD))] \
            if summary is not None and len(summary) else []

    def sections(self, folder) -> list[Section]:
        summary = folder.csv("input_dependence_summary.csv", required=False)
        if summary is None:
            return []
        trust = folder.csv("trust.csv")
        flags = trust[(trust["check"] == self.name) & (trust["metric"] == "flagged") & (trust["value"] == 1.0)]
        notes = [f"{m}: its static or black pair keeps more than {LOOK_THRESHOLD:.0%} of its real translation, so "
                 "its maps explain a residue on top of what it estimates without looking" for m in flags["model"]]
        return [Section(self.title, notes=notes, text=[
            "The estimate of each frame's step with the state the engine holds (the real sequence's, before the "
            "step) for edited pairs: frame t twice (static_share: the share of the real translation it keeps), "
            "both frames black (black_share), the pair reversed (reversed_tz_ratio: forward motion against the "
            "real one; -1 for a model that reads the motion), and the real pair with the state of a distant frame "
            "or the initial state (the change of the translation, over the real translation). A model is flagged "
            f"when its static or black pair keeps more than {LOOK_THRESHOLD:.0%} of the real translation.",
            *folder.differences("input_dependence_differences.csv")],
            tables=[table_html(summary, index=False)],
            figures=figure_of(folder, "input_dependence", "the ratios with their intervals; dashed: the "
                                                          f"{LOOK_THRESHOLD:.0%} of the flag"))]


INPUT_DEPENDENCE = register_check(InputDependenceCheck())
