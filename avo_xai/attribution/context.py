"""The recurrent context of attribution: one forward pass over the sequence gives the LSTM state
before every frame, so frame t is explained as pair (t-1, t) -> xi_t with that state fixed.
Nothing is ever re-run per frame."""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from avo_xai.inference.frames import FrameStack
from avo_xai.models.vonet import LSTMState, VONet


@dataclass
class RecurrentContext:
    """States before each pair of a FrameStack whose first frame is the sequence start."""

    first_frame: int  # sequence index of the stack's frame 0
    h: torch.Tensor  # (T, layers, hidden): state before the step that ends at local frame k+1
    c: torch.Tensor
    xi: torch.Tensor  # (T, 6) the model's output at each step
    seconds: float

    def state_before(self, frame: int) -> LSTMState:
        """(h, c), each (1, layers, hidden), before the step ending at sequence frame ``frame``."""
        k = frame - self.first_frame - 1
        if k < 0 or k >= len(self.h):
            raise IndexError(f"frame {frame} is outside the context (frames {self.first_frame + 1}.."
                             f"{self.first_frame + len(self.h)})")
        return self.h[k:k + 1], self.c[k:k + 1]

    def xi_at(self, frame: int) -> torch.Tensor:
        return self.xi[frame - self.first_frame - 1]


def compute_context(model: VONet, stack: FrameStack, batch: int = 16) -> RecurrentContext:
    """Run the encoder over every pair of ``stack`` in batches, then the LSTM step by step."""
    t0 = time.perf_counter()
    n = len(stack.frames)
    with torch.no_grad():
        feats = torch.cat([model.features(stack.pairs(a, min(a + batch, n))) for a in range(1, n, batch)])
        out = model.run_features(feats[None])
    return RecurrentContext(first_frame=stack.frames.start, h=out.h[0], c=out.c[0], xi=out.xi[0],
                            seconds=time.perf_counter() - t0)
