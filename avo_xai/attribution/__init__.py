"""Attribution for VO networks: the engine (IG and captum's other methods), its settings,
targets, baselines and the memory attribution of recurrent models.

Targets are small callables ``(xi (B, 6), T_star) -> (B,)``, baselines names, tensors or
callables ``(frame, seed) -> tensor`` (or motion baselines that replace the pair), and methods
small callable objects, so a user brings their own as with captum and pytorch-grad-cam; the
strings of the CLI name the built-in ones.
"""

from avo_xai.attribution.baselines import BASELINES, FrameBaseline, baseline_images, make_baseline
from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import IGSettings, SequenceExplainer, SequenceIG, completeness_warning
from avo_xai.attribution.memory import MemoryAttribution, MemoryResult
from avo_xai.attribution.methods import METHODS, FrameProblem, make_method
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
    "BASELINES", "COMPONENTS", "METHODS", "TARGETS", "AttributionCache", "AttributionResult", "Component",
    "FrameAttribution", "FrameBaseline", "FrameLoss", "FrameProblem", "IGSettings", "MemoryAttribution",
    "MemoryResult", "RotationNorm", "SequenceExplainer", "SequenceIG", "TranslationNorm", "baseline_images",
    "completeness_warning", "make_baseline", "make_method", "make_target",
]
