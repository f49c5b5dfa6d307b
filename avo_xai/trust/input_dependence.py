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

#: the probes, in the order of the table's columns
PAIR_PROBES = ("real", "static", "black", "reversed")
STATE_PROBES = ("distant_state", "initial_state")
#: a model whose static or black pair keeps more than this share of its real translation is flagged
LOOK_THRESHOLD = 0.10
#: how far (in frames) the state of the distant-state probe lies from the frame it is used at
DISTANT_FRAMES = 20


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
