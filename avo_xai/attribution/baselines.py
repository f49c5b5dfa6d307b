"""IG baselines, computed per frame in the network's input space (RGB in [0, 1] minus 0.5).

black: all pixels 0; blur: a strong Gaussian blur of the frame (structure removed, colour kept);
mean: the frame's mean colour; noise: uniform noise, seeded by frame so reruns agree.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from avo_xai.errors import AvoXaiError

BASELINES = ("black", "blur", "mean", "noise")
BLUR_SIGMA_PER_WIDTH = 1.0 / 20.0  # sigma = width / 20 pixels


def make_baseline(name: str, frame: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """Baseline for one normalised frame (1, 3, H, W)."""
    if name == "black":
        return torch.full_like(frame, -0.5)
    if name == "mean":
        return frame.mean(dim=(2, 3), keepdim=True).expand_as(frame).clone()
    if name == "blur":
        img = frame[0].permute(1, 2, 0).detach().cpu().numpy().astype(np.float32)
        sigma = max(1.0, frame.shape[-1] * BLUR_SIGMA_PER_WIDTH)
        out = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
        return torch.from_numpy(out).permute(2, 0, 1)[None].to(frame)
    if name == "noise":
        g = torch.Generator().manual_seed(int(seed))
        return (torch.rand(frame.shape, generator=g) - 0.5).to(frame)
    raise AvoXaiError(f"unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")


def baseline_name(baseline) -> str | None:
    """The name a baseline goes by in results and cache keys (None: unnamed tensor or callable)."""
    return baseline if isinstance(baseline, str) else getattr(baseline, "name", None)


def resolve_baseline(baseline):
    """A baseline name (the CLI's), a tensor like the frame, or a callable ``(frame, seed) ->
    tensor`` (the API's) -> a callable ``(frame, seed) -> tensor``."""
    if isinstance(baseline, str):
        if baseline not in BASELINES:
            raise AvoXaiError(f"unknown baseline {baseline!r}; choose one of {', '.join(BASELINES)}")
        return lambda frame, seed: make_baseline(baseline, frame, seed=seed)
    if isinstance(baseline, torch.Tensor):
        return lambda frame, seed: baseline.to(frame).expand_as(frame)
    if callable(baseline):
        return baseline
    raise AvoXaiError(f"a baseline is a name ({', '.join(BASELINES)}), a tensor or a callable, "
                      f"not {type(baseline).__name__}")
