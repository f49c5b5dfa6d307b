"""Does the model look? The probes of :mod:`avo_xai.trust.input_dependence` on models built in
the test whose answers are known: one that reads motion from its pair, one that ignores it."""

from __future__ import annotations

import numpy as np
import torch

from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.protocol import as_vo_model
from avo_xai.trust.input_dependence import probe_frames, summarise


class Looks(torch.nn.Module):
    """Forward motion = signed brightness change of the pair, no memory."""

    input_size = (32, 96)
    context = "none"

    def step(self, pair, state):
        a, b = pair[:, :3], pair[:, 3:]
        tz = 40.0 * (b.mean(dim=(1, 2, 3)) - a.mean(dim=(1, 2, 3)))
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), None


class Remembers(torch.nn.Module):
    """A speed kept in the state whatever the pair shows (the shortcut)."""

    input_size = (32, 96)
    context = "sequence"

    def initial_state(self, batch, like):
        return torch.full((batch, 1), 1.2, device=like.device)

    def step(self, pair, state):
        tz = state[:, 0] + 1e-3 * pair.mean(dim=(1, 2, 3))
        z = torch.zeros_like(tz)
        return torch.stack([z, z, tz, z, z, z], 1), state


def _table(module, kitti_mini, frames=(4, 8, 12)):
    model = as_vo_model(module, type(module).__name__)
    seq = KittiOdometry(kitti_mini).sequence("06")
    stack = FrameStack.load(seq, range(0, max(frames) + 1), model.input_size, progress=False)
    return probe_frames(model, stack, run_context(model, stack), list(frames), distance=3)


def test_a_model_that_looks_answers_each_probe(kitti_mini):
    table = _table(Looks(), kitti_mini)
    assert set(table.probe) == {"real", "static", "black", "reversed"}  # no state: no state rows
    s = summarise(table)
    assert s["static_trans_m"] < 1e-6 and s["black_trans_m"] < 1e-6
    real = table[table.probe == "real"].tz.to_numpy()
    np.testing.assert_allclose(table[table.probe == "reversed"].tz.to_numpy(), -real, rtol=1e-5, atol=1e-7)


def test_a_model_that_remembers_keeps_its_speed_on_every_probe(kitti_mini):
    table = _table(Remembers(), kitti_mini)
    s = summarise(table)
    assert s["static_share"] > 0.99 and s["black_share"] > 0.99 and s["reversed_tz_ratio"] > 0.99
    assert {"distant_state", "initial_state"} <= set(table.probe)
    assert table[table.probe == "distant_state"].state_frame.notna().all()
