"""Integrated gradients for VO networks: the engine, its settings, targets and baselines.

Targets are small callables ``(xi (B, 6), T_star) -> (B,)`` and baselines names, tensors or
callables ``(frame, seed) -> tensor``, so a user brings their own as with captum and
pytorch-grad-cam; the strings of the CLI name the built-in ones.
"""

from avo_xai.attribution.baselines import BASELINES, make_baseline
from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import IGSettings, SequenceIG, completeness_warning
from avo_xai.attribution.result import AttributionResult, FrameAttribution
from avo_xai.attribution.targets import (
    COMPONENTS,
    TARGETS,
    Component,
    FrameLoss,
    RotationNorm,
    TranslationNorm,
    make_target,
)

__all__ = [
    "BASELINES", "COMPONENTS", "TARGETS", "AttributionCache", "AttributionResult", "Component", "FrameAttribution",
    "FrameLoss", "IGSettings", "RotationNorm", "SequenceIG", "TranslationNorm", "completeness_warning",
    "make_baseline", "make_target",
]
