"""SO(3) / SE(3) exponential and logarithm maps, inverse, composition and adjoint.

Conventions: a twist is ``xi = (rho, phi)``, translation part first, rotation
part second; ``T = exp(xi^) = [[R, V(phi) rho], [0, 1]]`` with ``R = exp(phi^)`` and ``V`` the
left Jacobian of SO(3). Every function takes arbitrary leading batch dimensions ``(...)``.

One implementation serves two array kinds: a torch tensor (float32 or float64) gives a tensor of
the same dtype and device and is differentiable; a numpy array (or anything ``np.asarray``
accepts) is computed in float64 and comes back as a float64 numpy array.

Numerics: the coefficient functions (sin t / t and friends) switch to Taylor series near the
identity with the "double where" pattern: the closed form is evaluated on a substituted safe
angle wherever the series is used, so neither the value nor the autograd graph ever sees 0/0.
The logarithm takes the angle from ``atan2(|skew part|, (trace - 1) / 2)`` (accurate over the
whole range, no clamped ``acos``) and, near pi, where the skew part vanishes, recovers the axis
from the symmetric part and takes its sign from the skew part.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import torch

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

# Taylor branches are used for theta^2 below this (theta < 0.1). The series below carry five
# terms, so their truncation error at the switch is below 1e-17 for every coefficient, while the
# closed forms above it lose at most a few ulp of the final matrices to cancellation.
_SMALL_THETA2 = 1e-2
# In the logarithm the series in x^2 = (|skew| / cos)^2 of atan(x) / x is used below this.
_SMALL_LOG_X2 = 1e-4
# The logarithm uses the symmetric-part axis recovery where cos(theta) is below this
# (theta > ~2.69 rad): there sin(theta) < 0.44 and the skew part loses relative accuracy.
_NEAR_PI_COS = -0.9

# Series in u = theta^2 (coefficients of u^0 .. u^4).
_SIN_OVER_T = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880)  # sin(t) / t
_ONE_MINUS_COS_OVER_T2 = (1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800)  # (1 - cos t) / t^2
_T_MINUS_SIN_OVER_T3 = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800)  # (t - sin t) / t^3
# (1 - (t / 2) cot(t / 2)) / t^2, the K^2 coefficient of the inverse left Jacobian.
_INV_JAC_COEF = (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160)
# atan(x) / x in v = x^2.
_ATAN_OVER_X = (1.0, -1 / 3, 1 / 5, -1 / 7, 1 / 9)


# --------------------------------------------------------------------------- array dispatch


def _to_tensors(values: list[Any]) -> tuple[list[Any], bool]:
    """Convert the non-None values to tensors of one floating dtype and device.

    Returns the converted values and whether the caller gave numpy (no tensor at all)."""
    tensors = [v for v in values if isinstance(v, torch.Tensor)]
    if not tensors:
        return [None if v is None else torch.as_tensor(np.asarray(v, dtype=np.float64))
                for v in values], True
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    if not dtype.is_floating_point:
        dtype = torch.get_default_dtype()
    device = tensors[0].device
    out = []
    for v in values:
        if v is None:
            out.append(None)
        elif isinstance(v, torch.Tensor):
            out.append(v.to(device=device, dtype=dtype))
        else:
            out.append(torch.as_tensor(np.asarray(v), dtype=dtype, device=device))
    return out, False


def array_api(fn: Callable[..., torch.Tensor]) -> Callable[..., Any]:
    """Let a tensor function also take numpy arrays (computed in float64, returned as numpy).

    Every positional and keyword argument that is not None is treated as an array."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        keys = list(kwargs)
        converted, numpy_in = _to_tensors(list(args) + [kwargs[k] for k in keys])
        pos = converted[:len(args)]
        kw = dict(zip(keys, converted[len(args):]))
        result = fn(*pos, **kw)
        return result.detach().cpu().numpy() if numpy_in else result

    return wrapper


def _check_shape(x: torch.Tensor, tail: tuple[int, ...], name: str) -> None:
    if x.dim() < len(tail) or tuple(x.shape[x.dim() - len(tail):]) != tail:
        want = "(..., " + ", ".join(map(str, tail)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


# --------------------------------------------------------------------------- helpers


def _series(u: torch.Tensor, coeffs: tuple[float, ...]) -> torch.Tensor:
    """Evaluate sum_k coeffs[k] u^k by Horner's rule."""
    out = torch.full_like(u, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * u + c
    return out


def _exp_coefficients(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3 for t^2 = theta2, NaN-free at 0."""
    small = theta2 < _SMALL_THETA2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = torch.sqrt(safe2)
    sin_t = torch.sin(t)
    half_sinc = torch.sin(0.5 * t) / (0.5 * t)  # 1 - cos t = 2 sin^2(t/2): no cancellation
    a = torch.where(small, _series(theta2, _SIN_OVER_T), sin_t / t)
    b = torch.where(small, _series(theta2, _ONE_MINUS_COS_OVER_T2), 0.5 * half_sinc * half_sinc)
    c = torch.where(small, _series(theta2, _T_MINUS_SIN_OVER_T3), (t - sin_t) / (safe2 * t))
    return a, b, c


def _inv_jacobian_coefficient(theta2: torch.Tensor) -> torch.Tensor:
    """(1 - (t/2) cot(t/2)) / t^2, finite on [0, pi] (and up to 2 pi), NaN-free at 0."""
    small = theta2 < _SMALL_THETA2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    half = 0.5 * torch.sqrt(safe2)
    closed = (1.0 - half * torch.cos(half) / torch.sin(half)) / safe2
    return torch.where(small, _series(theta2, _INV_JAC_COEF), closed)


def _eye(n: int, like: torch.Tensor) -> torch.Tensor:
    return torch.eye(n, dtype=like.dtype, device=like.device)


def _hat(phi: torch.Tensor) -> torch.Tensor:
    x, y, z = phi.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([
        torch.stack([zero, -z, y], dim=-1),
        torch.stack([z, zero, -x], dim=-1),
        torch.stack([-y, x, zero], dim=-1),
    ], dim=-2)


def _skew_and_cos(rot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """w = vee(R - R^T) / 2 (= sin(theta) axis) and (trace R - 1) / 2 (= cos theta)."""
    w = 0.5 * torch.stack([
        rot[..., 2, 1] - rot[..., 1, 2],
        rot[..., 0, 2] - rot[..., 2, 0],
        rot[..., 1, 0] - rot[..., 0, 1],
    ], dim=-1)
    cos = 0.5 * (rot[..., 0, 0] + rot[..., 1, 1] + rot[..., 2, 2] - 1.0)
    return w, cos


def _safe_norm(sq: torch.Tensor) -> torch.Tensor:
    """sqrt(sq) whose gradient is 0 (not inf/NaN) where sq == 0."""
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))),
                       torch.zeros_like(sq))


def _angle(w: torch.Tensor, cos: torch.Tensor) -> torch.Tensor:
    return torch.atan2(_safe_norm((w * w).sum(-1)), cos)


def _assemble(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """[[R, t], [0, 0, 0, 1]] from (..., 3, 3) and (..., 3)."""
    top = torch.cat([rot, trans.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def _so3_exp(phi: torch.Tensor) -> torch.Tensor:
    theta2 = (phi * phi).sum(-1)
    a, b, _ = _exp_coefficients(theta2)
    k = _hat(phi)
    return _eye(3, phi) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _so3_log(rot: torch.Tensor) -> torch.Tensor:
    w, cos = _skew_and_cos(rot)
    s2 = (w * w).sum(-1)
    near_pi = cos < _NEAR_PI_COS
    small = (s2 < _SMALL_LOG_X2 * cos * cos) & (cos > 0) & ~near_pi

    # Generic and small-angle: phi = (theta / sin theta) w with theta = atan2(|w|, cos).
    regular = small | near_pi
    s = torch.sqrt(torch.where(regular, torch.ones_like(s2), s2))
    k_closed = torch.atan2(s, cos) / s
    cos_small = torch.where(small, cos, torch.ones_like(cos))
    x2 = torch.where(small, s2, torch.zeros_like(s2)) / (cos_small * cos_small)
    k_small = _series(x2, _ATAN_OVER_X) / cos_small  # atan(x)/x / cos, x = |w| / cos
    phi_main = torch.where(small, k_small, k_closed).unsqueeze(-1) * w

    # Near pi: R + R^T = 2 cos I + 2 (1 - cos) a a^T, so a a^T = (sym - cos I) / (1 - cos).
    # Elsewhere this branch runs on a fixed rotation by pi so that it stays finite.
    ref = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=rot.dtype, device=rot.device))
    rot_pi = torch.where(near_pi[..., None, None], rot, ref)
    w_pi, cos_pi = _skew_and_cos(rot_pi)
    outer = (0.5 * (rot_pi + rot_pi.transpose(-1, -2)) - cos_pi[..., None, None] * _eye(3, rot))
    outer = outer / (1.0 - cos_pi)[..., None, None]
    diag = torch.diagonal(outer, dim1=-2, dim2=-1)
    idx = diag.argmax(dim=-1, keepdim=True)
    row = torch.gather(outer, -2, idx.unsqueeze(-1).expand(*outer.shape[:-2], 1, 3)).squeeze(-2)
    axis = row / torch.sqrt(torch.gather(diag, -1, idx).clamp_min(1e-12))
    sign = torch.where((axis * w_pi).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(rot.dtype)
    phi_pi = (sign * _angle(w_pi, cos_pi).unsqueeze(-1)) * axis

    return torch.where(near_pi.unsqueeze(-1), phi_pi, phi_main)


# --------------------------------------------------------------------------- public API


@array_api
def so3_hat(phi: ArrayT) -> ArrayT:
    """(..., 3) rotation vectors to (..., 3, 3) skew-symmetric matrices (phi^ v = phi x v)."""
    _check_shape(phi, (3,), "phi")
    return _hat(phi)


@array_api
def so3_exp(phi: ArrayT) -> ArrayT:
    """Rotation vectors (..., 3) to rotation matrices (..., 3, 3) (Rodrigues' formula)."""
    _check_shape(phi, (3,), "phi")
    return _so3_exp(phi)


@array_api
def so3_log(rot: ArrayT) -> ArrayT:
    """Rotation matrices (..., 3, 3) to rotation vectors (..., 3) with angle in [0, pi].

    At exactly pi the sign of the axis is arbitrary; this returns the one whose largest
    component is positive."""
    _check_shape(rot, (3, 3), "R")
    return _so3_log(rot)


@array_api
def rotation_angle(rot: ArrayT) -> ArrayT:
    """Rotation angle in radians, in [0, pi], of (..., 3, 3) rotations or (..., 4, 4) poses."""
    if rot.dim() >= 2 and tuple(rot.shape[-2:]) == (4, 4):
        rot = rot[..., :3, :3]
    _check_shape(rot, (3, 3), "R")
    return _angle(*_skew_and_cos(rot))


@array_api
def se3_exp(xi: ArrayT) -> ArrayT:
    """Twists (..., 6) = (rho, phi) to poses (..., 4, 4): R = exp(phi^), t = V(phi) rho."""
    _check_shape(xi, (6,), "xi")
    rho, phi = xi[..., :3], xi[..., 3:]
    a, b, c = _exp_coefficients((phi * phi).sum(-1))
    k = _hat(phi)
    k2 = k @ k
    eye = _eye(3, xi)
    rot = eye + a[..., None, None] * k + b[..., None, None] * k2
    jac = eye + b[..., None, None] * k + c[..., None, None] * k2
    return _assemble(rot, (jac @ rho.unsqueeze(-1)).squeeze(-1))


@array_api
def se3_log(pose: ArrayT) -> ArrayT:
    """Poses (..., 4, 4) to twists (..., 6) = (rho, phi), rotation angle in [0, pi]."""
    _check_shape(pose, (4, 4), "T")
    phi = _so3_log(pose[..., :3, :3])
    d = _inv_jacobian_coefficient((phi * phi).sum(-1))
    k = _hat(phi)
    jac_inv = _eye(3, pose) - 0.5 * k + d[..., None, None] * (k @ k)
    rho = (jac_inv @ pose[..., :3, 3:4]).squeeze(-1)
    return torch.cat([rho, phi], dim=-1)


@array_api
def se3_inverse(pose: ArrayT) -> ArrayT:
    """Inverse of rigid transforms (..., 4, 4) as (R^T, -R^T t), not a general matrix inverse."""
    _check_shape(pose, (4, 4), "T")
    rot_t = pose[..., :3, :3].transpose(-1, -2)
    return _assemble(rot_t, -(rot_t @ pose[..., :3, 3:4]).squeeze(-1))


@array_api
def se3_compose(first: ArrayT, second: ArrayT) -> ArrayT:
    """first @ second for (broadcastable) batches of (..., 4, 4) poses."""
    _check_shape(first, (4, 4), "A")
    _check_shape(second, (4, 4), "B")
    return first @ second


@array_api
def se3_adjoint(pose: ArrayT) -> ArrayT:
    """Adjoint (..., 6, 6) of poses (..., 4, 4) for the (rho, phi) ordering:
    Ad_T = [[R, t^ R], [0, R]], so that exp(Ad_T xi) = T exp(xi) inv(T)."""
    _check_shape(pose, (4, 4), "T")
    rot = pose[..., :3, :3]
    top = torch.cat([rot, _hat(pose[..., :3, 3]) @ rot], dim=-1)
    bottom = torch.cat([torch.zeros_like(rot), rot], dim=-1)
    return torch.cat([top, bottom], dim=-2)


__all__ = [
    "rotation_angle",
    "se3_adjoint",
    "se3_compose",
    "se3_exp",
    "se3_inverse",
    "se3_log",
    "so3_exp",
    "so3_hat",
    "so3_log",
]
