"""Baselines, images in [0, 1] like every input of an explanation (each model's ``preprocess``
maps them to its network input). Image baselines are computed per frame; motion baselines
replace the whole pair by another frame of the sequence.

black: all pixels 0; blur: a strong Gaussian blur of the frame (structure removed, colour kept);
mean: the frame's mean colour; noise: uniform noise, seeded by frame so reruns agree.
static: the previous frame twice, "no motion visible": the path runs from a still camera to the
real pair, so the attribution explains the motion the pair shows rather than its image content.
frame-K: frame t-K twice (frame-1 is static; frame-0 the current frame twice).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from avo_xai.errors import AvoXaiError

IMAGE_BASELINES = ("black", "blur", "mean", "noise")
BASELINES = IMAGE_BASELINES + ("static",)  # and frame-K (FrameBaseline)
BLUR_SIGMA_PER_WIDTH = 1.0 / 20.0  # sigma = width / 20 pixels


def make_baseline(name: str, image: torch.Tensor, seed: int = 0) -> torch.Tensor:
    """Baseline of one image (1, 3, H, W) in [0, 1], in the same space."""
    if name == "black":
        return torch.zeros_like(image)
    if name == "mean":
        return image.mean(dim=(2, 3), keepdim=True).expand_as(image).clone()
    if name == "blur":
        img = image[0].permute(1, 2, 0).detach().cpu().numpy().astype(np.float32)
        sigma = max(1.0, image.shape[-1] * BLUR_SIGMA_PER_WIDTH)
        out = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
        return torch.from_numpy(out).permute(2, 0, 1)[None].to(image)
    if name == "noise":
        g = torch.Generator().manual_seed(int(seed))
        return torch.rand(image.shape, generator=g).to(image)
    raise AvoXaiError(f"unknown baseline {name!r}; choose one of {_CHOICES}")


_CHOICES = ", ".join(BASELINES) + " or frame-K (frame t-K twice)"


@dataclass(frozen=True)
class FrameBaseline:
    """A motion baseline: frame ``t + offset`` shown twice (no motion visible), in place of the
    pair (t-1, t). ``offset`` -1 is ``static``; offsets name the current or earlier frames."""

    offset: int = -1

    def __post_init__(self) -> None:
        if self.offset > 0:
            raise AvoXaiError(f"baseline frame+{self.offset} names a later frame; a frame baseline shows "
                              "the current or an earlier frame twice (frame-1 is static)")

    @property
    def name(self) -> str:
        return "static" if self.offset == -1 else f"frame-{-self.offset}"

    def pair_images(self, stack, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Both baseline images (1, 3, H, W) in [0, 1] for frame t of ``stack``."""
        k = t + self.offset
        if k < stack.frames.start:
            raise AvoXaiError(f"baseline {self.name} of frame {t} needs frame {k}, before the sequence "
                              f"start; start --frames at {stack.frames.start - self.offset} or later")
        img = stack.images(k - stack.frames.start, k - stack.frames.start + 1)
        return img, img.clone()


def parse_baseline(text: str):
    """A CLI baseline: an image baseline name, ``static`` or ``frame-K``."""
    text = text.strip()
    if text in IMAGE_BASELINES:
        return text
    if text == "static":
        return FrameBaseline(-1)
    m = re.fullmatch(r"frame([-+]?)(\d+)", text)
    if m:
        k = int(m.group(2))
        return FrameBaseline(k if m.group(1) == "+" else -k)
    raise AvoXaiError(f"unknown baseline {text!r}; choose one of {_CHOICES}")


@dataclass(frozen=True)
class PairBaseline:
    """A baseline that gives both images of frame t from the sequence: ``fn(stack, t) ->
    (base_prev, base_cur)``, (1, 3, H, W) images in [0, 1] (a user's own motion baseline)."""

    fn: object
    name: str = "custom"

    def pair_images(self, stack, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.fn(stack, t)
        if not (isinstance(out, tuple | list) and len(out) == 2):
            raise AvoXaiError(f"the baseline {self.name!r} must return (base_prev, base_cur), got {type(out).__name__}")
        return tuple(torch.as_tensor(b)[None] if torch.as_tensor(b).ndim == 3 else torch.as_tensor(b) for b in out)


def is_pair_baseline(baseline) -> bool:
    """Whether ``baseline`` replaces the whole pair from the sequence (a motion baseline)."""
    return callable(getattr(baseline, "pair_images", None))


def baseline_images(baseline, stack, t: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Both baseline images (1, 3, H, W) of frame t in [0, 1] for any baseline (name, tensor,
    callable or motion baseline); the seeds are those the engine uses (``seed`` of the settings)."""
    if isinstance(baseline, str):
        baseline = parse_baseline(baseline)
    if is_pair_baseline(baseline):
        return baseline.pair_images(stack, t)
    fn = resolve_baseline(baseline)
    images = stack.images(t - 1 - stack.frames.start, t + 1 - stack.frames.start)
    s = seed * 1000003 + 2 * t
    return fn(images[0:1], s), fn(images[1:2], s + 1)


def baseline_name(baseline) -> str | None:
    """The name a baseline goes by in results and cache keys (None: unnamed tensor or callable)."""
    return baseline if isinstance(baseline, str) else getattr(baseline, "name", None)


def resolve_baseline(baseline):
    """A baseline name (the CLI's), a tensor like the image, or a callable ``(image, seed) ->
    image`` (the API's; images in [0, 1]) -> a callable ``(image, seed) -> image``."""
    if isinstance(baseline, str):
        if baseline not in IMAGE_BASELINES:
            parse_baseline(baseline)  # a motion baseline is not per image, or an unknown name
            raise AvoXaiError(f"baseline {baseline!r} replaces the whole pair; pass it through the engine")
        return lambda frame, seed: make_baseline(baseline, frame, seed=seed)
    if isinstance(baseline, torch.Tensor):
        return lambda frame, seed: baseline.to(frame).expand_as(frame)
    if callable(baseline):
        return baseline
    raise AvoXaiError(f"a baseline is a name ({_CHOICES}), a tensor or a callable, "
                      f"not {type(baseline).__name__}")
