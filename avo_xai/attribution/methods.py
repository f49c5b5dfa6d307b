"""Attribution methods behind one interface, all from captum (or the model's own attention).

A method explains one frame: it receives a :class:`FrameProblem` (the explained function of
the pair with the recurrent state held fixed, both images in [0, 1], their baselines) and
returns an attribution for each image, (1, 3, H, W). Methods are small classes, as in captum
and pytorch-grad-cam; a user may pass any object with the same attributes and ``__call__``.

``completeness``: the method's attributions sum to F(x) - F(baseline) (IG, and GradientShap in
expectation), so the engine checks it. ``pair_map``: one map for the pair (Grad-CAM and attention
see both images stacked); it is stored split equally over both images and their channels, so
that the combined saliency is the map itself.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from captum.attr import (
    FeatureAblation,
    GradientShap,
    InputXGradient,
    IntegratedGradients,
    LayerAttribution,
    LayerGradCam,
    NoiseTunnel,
    Occlusion,
    Saliency,
)

from avo_xai.errors import AvoXaiError


@runtime_checkable
class Method(Protocol):
    """What the engine asks of an attribution method: a ``name`` (results and cache keys), the
    ``signed``, ``completeness`` and ``pair_map`` properties described in the module, and a call
    that explains one :class:`FrameProblem` with an attribution per image, (1, 3, H, W) each."""

    name: str
    signed: bool
    completeness: bool
    pair_map: bool

    def __call__(self, problem: FrameProblem) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass
class FrameProblem:
    """One frame to explain: ``forward(prev, cur, *args) -> (B,)`` is the target of the step
    with the state held fixed; images (1, 3, H, W) in [0, 1]."""

    forward: Callable
    prev: torch.Tensor
    cur: torch.Tensor
    base_prev: torch.Tensor
    base_cur: torch.Tensor
    args: tuple
    frame: int
    seed: int
    model: object
    steps: int = 50
    internal_batch: int | None = None
    labels: tuple[np.ndarray, np.ndarray] | None = None  # segmentation ids of both images (H, W)
    extras: dict = field(default_factory=dict)  # what a method reports beside its maps

    @property
    def inputs(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.prev, self.cur

    @property
    def baselines(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.base_prev, self.base_cur


class IntegratedGradientsMethod:
    """Integrated gradients (Sundararajan et al. 2017), Gauss-Legendre steps."""

    name, signed, completeness, pair_map = "ig", True, True, False

    def __call__(self, p: FrameProblem):
        ig = IntegratedGradients(p.forward)
        return ig.attribute(p.inputs, baselines=p.baselines, additional_forward_args=p.args, n_steps=p.steps,
                            method="gausslegendre", internal_batch_size=p.internal_batch)


class SaliencyMethod:
    """The plain input gradient (Simonyan et al. 2014), signed."""

    name, signed, completeness, pair_map = "saliency", True, False, False

    def __call__(self, p: FrameProblem):
        # inputs that ask for their gradient already: captum would set it and warn on every frame
        inputs = tuple(x.detach().requires_grad_(True) for x in p.inputs)
        return Saliency(p.forward).attribute(inputs, additional_forward_args=p.args, abs=False)


class InputXGradientMethod:
    """captum's InputXGradient, measured from the baseline: gradient times (input - baseline),
    so that it is IG's one-step estimate and shares its units (with the black baseline, images in
    [0, 1], it is gradient times input as published)."""

    name, signed, completeness, pair_map = "input_x_gradient", True, False, False

    def __call__(self, p: FrameProblem):
        def shifted(d_prev, d_cur, *args):
            return p.forward(p.base_prev + d_prev, p.base_cur + d_cur, *args)

        return InputXGradient(shifted).attribute((p.prev - p.base_prev, p.cur - p.base_cur),
                                                 additional_forward_args=p.args)


@dataclass
class NoiseTunnelMethod:
    """SmoothGrad or VarGrad (captum's NoiseTunnel) over IG: Gaussian noise of ``sigma`` times
    the input's range (images in [0, 1]: range 1) on the input, ``samples`` draws."""

    kind: str = "smoothgrad"  # or "vargrad"
    samples: int = 8
    sigma: float = 0.15

    signed, completeness, pair_map = True, False, False

    @property
    def name(self) -> str:
        return self.kind

    def __call__(self, p: FrameProblem):
        torch.manual_seed(p.seed)  # NoiseTunnel draws from torch's global generator
        nt = NoiseTunnel(IntegratedGradients(p.forward))
        return nt.attribute(p.inputs, baselines=p.baselines, additional_forward_args=p.args, n_steps=p.steps,
                            method="gausslegendre", internal_batch_size=p.internal_batch,
                            nt_type="smoothgrad" if self.kind == "smoothgrad" else "vargrad",
                            nt_samples=self.samples, nt_samples_batch_size=1, stdevs=self.sigma * 1.0)


@dataclass
class GradientShapMethod:
    """GradientShap: expected gradients from baselines around the chosen one (its noise, std
    ``sigma``) along random points of the path; completeness holds in expectation."""

    samples: int = 16
    sigma: float = 0.05

    name, signed, completeness, pair_map = "gradient_shap", True, True, False

    def __call__(self, p: FrameProblem):
        torch.manual_seed(p.seed)
        return GradientShap(p.forward).attribute(p.inputs, baselines=p.baselines, additional_forward_args=p.args,
                                                 n_samples=self.samples, stdevs=self.sigma)


@dataclass
class OcclusionMethod:
    """Occlusion (Zeiler and Fergus 2014): patches of ``window`` pixels replaced by the baseline,
    sliding by ``stride``; a perturbation method without gradients."""

    window: int = 16
    stride: int = 16
    per_eval: int = 16

    name, signed, completeness, pair_map = "occlusion", True, False, False

    def __call__(self, p: FrameProblem):
        shape, strides = (3, self.window, self.window), (3, self.stride, self.stride)
        return Occlusion(p.forward).attribute(p.inputs, sliding_window_shapes=(shape, shape), strides=(strides, strides),
                                              baselines=p.baselines, additional_forward_args=p.args,
                                              perturbations_per_eval=self.per_eval)


class FeatureAblationMethod:
    """FeatureAblation with the segmentation classes as features: each class is replaced by the
    baseline in both images at once, and the change of the output is spread over its pixels, so
    that a class's attribution mass is its ablation effect (category importance without
    gradients: a direct cross-check of the consistency analysis)."""

    name, signed, completeness, pair_map = "feature_ablation", True, False, False

    def __call__(self, p: FrameProblem):
        if p.labels is None:
            raise AvoXaiError("method feature_ablation needs segmentation masks (--seg-masks, or the built-in "
                              "data's own); choose another --method")
        ids = np.unique(np.concatenate([p.labels[0].ravel(), p.labels[1].ravel()]))
        remap = {int(v): k for k, v in enumerate(ids)}
        masks = tuple(torch.as_tensor(np.vectorize(remap.get)(lab), dtype=torch.long, device=p.prev.device)[None, None]
                      for lab in p.labels)
        a_prev, a_cur = FeatureAblation(p.forward).attribute(p.inputs, baselines=p.baselines,
                                                             additional_forward_args=p.args, feature_mask=masks)
        counts = torch.bincount(torch.cat([m.ravel() for m in masks]), minlength=len(ids)).to(a_prev) * 3
        return a_prev / counts[masks[0]], a_cur / counts[masks[1]]


def _last_conv(model) -> torch.nn.Module:
    encoder = getattr(model, "encoder", None)
    if encoder is not None and len(list(encoder.children())):
        return list(encoder.children())[-1]
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)] if isinstance(model, torch.nn.Module) else []
    if not convs:
        raise AvoXaiError("method gradcam needs a convolutional layer; this model has none (pass layer=...)")
    return convs[-1]


def _split_pair_map(m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One (1, 1, H, W) map of the pair -> equal parts for both images and their channels."""
    part = (m / 6.0).expand(1, 3, *m.shape[-2:]).contiguous()
    return part, part.clone()


@dataclass
class GradCamMethod:
    """Grad-CAM (Selvaraju et al. 2017) on the last encoder layer (or ``layer``), signed (no
    ReLU), upsampled bilinearly to the input; one map for the pair."""

    layer: torch.nn.Module | None = None

    name, signed, completeness, pair_map = "gradcam", True, False, True

    def __call__(self, p: FrameProblem):
        layer = self.layer or _last_conv(p.model)
        cam = LayerGradCam(p.forward, layer).attribute(p.inputs, additional_forward_args=p.args,
                                                       relu_attributions=False)
        cam = LayerAttribution.interpolate(cam.sum(1, keepdim=True), tuple(p.prev.shape[-2:]), "bilinear")
        return _split_pair_map(cam)


@dataclass
class AttentionMethod:
    """AVO's own self-attention: the attention row of a query region (mean over its positions,
    over heads), upsampled to the input; ``query`` is (top, left, bottom, right) in fractions of
    the image, the centre by default. Reports gamma, the weight of the attention branch."""

    query: tuple[float, float, float, float] = (0.35, 0.35, 0.65, 0.65)

    name, signed, completeness, pair_map = "attention", False, False, True

    def __call__(self, p: FrameProblem):
        attention = getattr(p.model, "attention", None)
        if attention is None or not hasattr(attention, "attention_map"):
            raise AvoXaiError("method attention needs a model with self-attention (AVO); choose another --method")
        with torch.no_grad():
            pair = torch.cat([p.model.preprocess(p.prev), p.model.preprocess(p.cur)], dim=1)
            x = p.model.encoder(pair)
            lam = attention.attention_map(x).mean(1)[0]  # (n, n) rows: queries
        h, w = x.shape[-2:]
        top, left, bottom, right = self.query
        rows = [i * w + j for i in range(h) for j in range(w)
                if top <= (i + 0.5) / h <= bottom and left <= (j + 0.5) / w <= right]
        if not rows:  # a query region smaller than one position: the nearest one
            rows = [int((top + bottom) / 2 * h) * w + int((left + right) / 2 * w)]
        row = lam[rows].mean(0).view(1, 1, h, w)
        p.extras["gamma"] = float(attention.gamma.detach().reshape(-1)[0])
        return _split_pair_map(LayerAttribution.interpolate(row, tuple(p.prev.shape[-2:]), "bilinear"))


#: the CLI's method names
METHODS: dict[str, Callable[[], object]] = {
    "ig": IntegratedGradientsMethod,
    "saliency": SaliencyMethod,
    "input_x_gradient": InputXGradientMethod,
    "smoothgrad": lambda: NoiseTunnelMethod("smoothgrad"),
    "vargrad": lambda: NoiseTunnelMethod("vargrad"),
    "gradient_shap": GradientShapMethod,
    "occlusion": OcclusionMethod,
    "feature_ablation": FeatureAblationMethod,
    "gradcam": GradCamMethod,
    "attention": AttentionMethod,
}


def make_method(name: str):
    if name not in METHODS:
        raise AvoXaiError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    return METHODS[name]()


def resolve_method(method):
    """A method name (the CLI's) or a method object (the API's)."""
    if isinstance(method, str):
        return make_method(method)
    if not callable(method) or not hasattr(method, "name"):
        raise AvoXaiError("a method is a name or a callable object with a name (see avo_xai.attribution.methods)")
    return method


def method_name(method) -> str:
    return method if isinstance(method, str) else method.name


def method_params(method) -> dict:
    """The parameters that distinguish one method object from another of the same name."""
    if isinstance(method, str):
        method = make_method(method)
    params = {k: v for k, v in vars(method).items() if isinstance(v, (int, float, str, tuple, bool))}
    return {"name": method.name, **params}
