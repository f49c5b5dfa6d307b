"""Attribution for VO networks, as captum.attr is laid out: the method classes (each a small
callable explaining one :class:`FrameProblem`, behind the :class:`Method` protocol), the engine
that runs one over a frame range (:class:`SequenceExplainer`, configured by
:class:`AttributionSettings`), the function every method explains (:class:`ExplainedFunction`),
targets, baselines, the memory attribution of recurrent models and the attribution cache.

Targets are small callables ``(xi (B, 6), T_star) -> (B,)``, baselines names, tensors, callables
``(image, seed) -> image`` or motion baselines that replace the pair (images in [0, 1]), and
methods objects of the protocol, so a user brings their own as with captum and
pytorch-grad-cam; the strings of the CLI name the built-in ones.
"""

from avo_xai.attribution.baselines import BASELINES, FrameBaseline, PairBaseline, baseline_images, make_baseline
from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.attribution.explained import ExplainedFunction, completeness_warning
from avo_xai.attribution.memory import MemoryAttribution, MemoryResult
from avo_xai.attribution.methods import (
    METHODS,
    AttentionMethod,
    FeatureAblationMethod,
    FrameProblem,
    GradCamMethod,
    GradientShapMethod,
    InputXGradientMethod,
    IntegratedGradientsMethod,
    Method,
    NoiseTunnelMethod,
    OcclusionMethod,
    SaliencyMethod,
    make_method,
)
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
    "BASELINES", "COMPONENTS", "METHODS", "TARGETS", "AttentionMethod", "AttributionCache", "AttributionResult",
    "AttributionSettings", "Component", "ExplainedFunction", "FeatureAblationMethod", "FrameAttribution",
    "FrameBaseline", "FrameLoss", "FrameProblem", "GradCamMethod", "GradientShapMethod", "InputXGradientMethod",
    "IntegratedGradientsMethod", "MemoryAttribution", "MemoryResult", "Method", "NoiseTunnelMethod",
    "OcclusionMethod", "PairBaseline", "RotationNorm", "SaliencyMethod", "SequenceExplainer", "TranslationNorm",
    "baseline_images", "completeness_warning", "make_baseline", "make_method", "make_target",
]
