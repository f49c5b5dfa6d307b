"""captum's infidelity and max-sensitivity for an explanation of an image pair, with noise
scaled to the [0, 1] input range."""

from __future__ import annotations

from collections.abc import Callable

import torch
from captum.metrics import infidelity as captum_infidelity
from captum.metrics import sensitivity_max

from avo_xai.errors import AvoXaiError
from avo_xai.trust.curves import PairForward

#: ``(prev, cur) -> (attr_prev, attr_cur)``: an explanation of a PairForward, shaped like its inputs.
ExplainFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


# -- captum's infidelity and sensitivity for the pair --------------------------------------------

def _batched(t: torch.Tensor, name: str) -> torch.Tensor:
    if t.ndim == 3:
        t = t.unsqueeze(0)
    if t.ndim != 4:
        raise AvoXaiError(f"{name} must be (B, 3, H, W) or (3, H, W), not shape {tuple(t.shape)}")
    return t.float()


def _pair(values, name: str) -> tuple[torch.Tensor, torch.Tensor]:
    if not (isinstance(values, (tuple, list)) and len(values) == 2):
        raise AvoXaiError(f"{name} must be a pair (prev, cur) of tensors")
    return _batched(torch.as_tensor(values[0]), f"{name}[0]"), _batched(torch.as_tensor(values[1]), f"{name}[1]")


def _examples_per_batch(batch: int, bsz: int, n_perturb: int) -> int:
    """captum's ``max_examples_per_batch``: whole multiples of the input batch, at most all."""
    return bsz * min(max(batch // bsz, 1), n_perturb)


def infidelity(forward: PairForward, inputs, attributions, baselines=None, n_perturb: int = 32,
               sigma: float = 0.05, seed: int = 0, normalize: bool = False, batch: int = 16) -> torch.Tensor:
    """(B,) infidelity (Yeh et al. 2019) of an attribution of the pair via
    :func:`captum.metrics.infidelity`: E[(attr . I - (F(x) - F(x - I)))^2] over Gaussian noise I
    of std ``sigma`` in the [0, 1] input range (x - I clipped to it), seeded.

    ``inputs``, ``attributions``: (prev, cur), (B, 3, H, W) or (3, H, W) each. Without
    ``baselines`` the attribution is per unit of input (a gradient); with them it is relative to
    the baseline (IG, gradient x (x - b)), and I enters as I / (x - b), captum's convention for
    attributions multiplied by inputs. ``normalize`` rescales the attribution by the least-squares
    factor first (scale-free). 0 is perfectly faithful to first order."""
    x = _pair(inputs, "inputs")
    attr = _pair(attributions, "attributions")
    base = None if baselines is None else _pair(baselines, "baselines")
    if any(a.shape != i.shape for a, i in zip(attr, x)):
        raise AvoXaiError("attributions and inputs differ in shape; pass one map per image of the pair")
    gen = torch.Generator().manual_seed(seed)

    def perturb(inputs_, baselines_=None):
        noisy = tuple((t - sigma * torch.randn(t.shape, generator=gen)).clamp(0.0, 1.0) for t in inputs_)
        if baselines_ is None:
            steps = tuple(t - n for t, n in zip(inputs_, noisy))
        else:
            steps = tuple(torch.where(t != bb, (t - n) / torch.where(t != bb, t - bb, 1.0), t - n)
                          for t, n, bb in zip(inputs_, noisy, baselines_))
        return steps, noisy

    per = _examples_per_batch(batch, len(x[0]), n_perturb)
    with torch.no_grad():
        return captum_infidelity(forward, perturb, x, attr, baselines=base, n_perturb_samples=n_perturb,
                                 max_examples_per_batch=per, normalize=normalize)


def sensitivity(explain_fn: ExplainFn, inputs, radius: float = 0.02, n_perturb: int = 10, seed: int = 0,
                batch: int = 16) -> torch.Tensor:
    """(B,) max-sensitivity (Yeh et al. 2019) of an explanation via
    :func:`captum.metrics.sensitivity_max`: the largest relative change ||e(x') - e(x)|| / ||e(x)||
    (Frobenius norm over both maps) for x' uniform in the L-infinity ball of ``radius`` around x,
    in the [0, 1] input range (clipped to it), seeded. 0: the explanation is locally constant.

    ``explain_fn(prev, cur) -> (attr_prev, attr_cur)`` runs with gradients enabled (captum calls
    it under ``torch.no_grad``), so gradient methods work unchanged."""
    x = _pair(inputs, "inputs")
    gen = torch.Generator().manual_seed(seed)

    def perturb(inputs_, perturb_radius):
        return tuple((t + (2 * torch.rand(t.shape, generator=gen) - 1) * perturb_radius).clamp(0.0, 1.0)
                     for t in inputs_)

    def explain(inputs_):
        with torch.enable_grad():
            out = explain_fn(*inputs_)
        return tuple(t.detach() for t in out)

    per = _examples_per_batch(batch, len(x[0]), n_perturb)
    return sensitivity_max(explain, x, perturb_func=perturb, perturb_radius=radius, n_perturb_samples=n_perturb,
                           max_examples_per_batch=per)
