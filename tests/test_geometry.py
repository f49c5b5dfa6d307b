"""SE(3) geometry: exp/log round trips, closed forms, gradients, float32 accuracy and real
KITTI ground-truth poses."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from avo_xai.data.poses import read_pose_file
from avo_xai.geometry import (
    integrate_increments,
    integrate_xi,
    relative_poses,
    rotation_angle,
    se3_adjoint,
    se3_compose,
    se3_exp,
    se3_inverse,
    se3_log,
    so3_exp,
    so3_hat,
    so3_log,
    targets_from_poses,
)

PI = math.pi
PROPERTY = settings(max_examples=150, deadline=None)


# --------------------------------------------------------------------------- references
# Independent constructions (not the code under test) used as known values.


def quaternion_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), the textbook formula."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def axis_angle_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by angle about axis via the quaternion (cos(a/2), sin(a/2) axis)."""
    axis = axis / np.linalg.norm(axis)
    return quaternion_rotation(np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis]))


def pose(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = trans
    return out


def project_to_so3(poses: np.ndarray) -> np.ndarray:
    """Replace each rotation block by its nearest rotation (SVD); KITTI stores 7 digits only."""
    u, _, vt = np.linalg.svd(poses[:, :3, :3])
    out = poses.copy()
    out[:, :3, :3] = u @ vt
    return out


# --------------------------------------------------------------------------- strategies

unit = st.floats(-1.0, 1.0, allow_nan=False)
axes = st.tuples(unit, unit, unit).map(np.array).filter(lambda a: np.linalg.norm(a) > 0.1).map(
    lambda a: a / np.linalg.norm(a))
angles = st.one_of(st.just(0.0), st.floats(0.0, 1e-6), st.floats(0.0, 0.2),
                   st.floats(0.0, PI - 1e-3), st.floats(PI - 0.3, PI - 1e-3))
translations = st.tuples(*[st.floats(-100.0, 100.0, allow_nan=False)] * 3).map(np.array)
twists = st.builds(lambda rho, axis, angle: np.concatenate([rho, axis * angle]),
                   translations, axes, angles)
quaternions = st.tuples(unit, unit, unit, unit).map(np.array).filter(
    lambda q: np.linalg.norm(q) > 0.1)
poses = st.builds(lambda q, t: pose(quaternion_rotation(q), t), quaternions, translations)


# --------------------------------------------------------------------------- round trips


@PROPERTY
@given(twists)
def test_se3_log_inverts_exp(xi):
    np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, rtol=0, atol=1e-9)


@PROPERTY
@given(axes, angles)
def test_so3_log_inverts_exp_and_angle_is_norm(axis, angle):
    phi = axis * angle
    rot = so3_exp(phi)
    np.testing.assert_allclose(rot, axis_angle_rotation(axis, angle), rtol=0, atol=1e-12)
    np.testing.assert_allclose(so3_log(rot), phi, rtol=0, atol=1e-10)
    assert rotation_angle(rot) == pytest.approx(angle, abs=1e-12)


@PROPERTY
@given(poses)
def test_se3_exp_inverts_log_on_random_poses(T):
    xi = se3_log(T)
    assert np.linalg.norm(xi[3:]) <= PI + 1e-12
    np.testing.assert_allclose(se3_exp(xi), T, rtol=0, atol=1e-9)


@PROPERTY
@given(poses, poses)
def test_inverse_and_compose_identities(a, b):
    np.testing.assert_allclose(se3_inverse(a), np.linalg.inv(a), rtol=0, atol=1e-10)
    np.testing.assert_allclose(se3_compose(a, se3_inverse(a)), np.eye(4), rtol=0, atol=1e-12)
    np.testing.assert_allclose(se3_inverse(se3_inverse(a)), a, rtol=0, atol=1e-12)
    np.testing.assert_allclose(se3_compose(a, b), a @ b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(se3_inverse(se3_compose(a, b)),
                               se3_compose(se3_inverse(b), se3_inverse(a)), rtol=0, atol=1e-10)


@PROPERTY
@given(poses, twists)
def test_adjoint_conjugates_the_exponential(T, xi):
    xi = xi / 10.0  # keep |Ad xi| small enough that exp is compared, not wrapped angles
    lhs = se3_exp(se3_adjoint(T) @ xi)
    rhs = T @ se3_exp(xi) @ np.linalg.inv(T)
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-9)


@PROPERTY
@given(twists, st.integers(2, 50))
def test_exp_is_a_one_parameter_subgroup(xi, n):
    """exp(xi) = exp(xi / n)^n: checks V(phi) against the flow it integrates."""
    step = se3_exp(xi / n)
    np.testing.assert_allclose(np.linalg.matrix_power(step, n), se3_exp(xi), rtol=0, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(twists, poses)
def test_numpy_and_torch_agree(xi, T):
    cases = [(se3_exp, xi), (se3_log, T), (so3_exp, xi[3:]), (so3_log, T[:3, :3]),
             (so3_hat, xi[3:]), (se3_inverse, T), (se3_adjoint, T), (rotation_angle, T)]
    for fn, arg in cases:
        as_numpy = fn(arg)
        as_torch = fn(torch.from_numpy(arg))
        assert isinstance(as_numpy, np.ndarray) and as_numpy.dtype == np.float64
        assert isinstance(as_torch, torch.Tensor) and as_torch.dtype == torch.float64
        np.testing.assert_allclose(as_torch.numpy(), as_numpy, rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- closed forms


def test_hat_is_the_cross_product():
    a, b = np.array([0.3, -1.2, 2.0]), np.array([-0.7, 0.4, 1.5])
    np.testing.assert_allclose(so3_hat(a) @ b, np.cross(a, b), atol=1e-15)


def test_pure_translation():
    xi = np.array([1.5, -2.0, 3.25, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(se3_exp(xi), pose(np.eye(3), xi[:3]))
    np.testing.assert_array_equal(se3_log(pose(np.eye(3), xi[:3])), xi)


@pytest.mark.parametrize("theta", [1e-9, 0.05, 0.7, 2.0, 3.0])
def test_rotation_about_z(theta):
    c, s = math.cos(theta), math.sin(theta)
    expected = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    rot = so3_exp(np.array([0.0, 0.0, theta]))
    np.testing.assert_allclose(rot, expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(so3_log(expected), [0.0, 0.0, theta], rtol=1e-13, atol=1e-16)
    assert rotation_angle(expected) == pytest.approx(theta, rel=1e-13)


@pytest.mark.parametrize("theta", [1e-5, PI / 2, 2.5])
def test_screw_motion(theta):
    """Body velocity (1, 0, v) with yaw rate theta for unit time: integrating the heading,
    position = int_0^1 R_z(theta s) (1, 0, v) ds = (sin t / t, (1 - cos t) / t, v)."""
    v = 0.75
    xi = np.array([1.0, 0.0, v, 0.0, 0.0, theta])
    expected_t = [math.sin(theta) / theta, 2 * math.sin(theta / 2) ** 2 / theta, v]  # no 1 - cos
    T = se3_exp(xi)
    np.testing.assert_allclose(T[:3, 3], expected_t, rtol=0, atol=1e-14)
    np.testing.assert_allclose(T[:3, :3], so3_exp(xi[3:]), atol=0)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(se3_log(T), xi, rtol=0, atol=1e-13)


def test_half_turn_screw_motion_by_hand():
    T = se3_exp(np.array([1.0, 0.0, 0.0, 0.0, 0.0, PI / 2]))
    np.testing.assert_allclose(T[:3, 3], [2 / PI, 2 / PI, 0.0], atol=1e-15)


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0.3, -0.5, 0.8],
                                  [-0.2, -0.1, 0.97]])
def test_log_exactly_at_pi(axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    rot = axis_angle_rotation(axis, PI)
    phi = so3_log(rot)
    assert np.linalg.norm(phi) == pytest.approx(PI, abs=1e-12)
    assert min(np.abs(phi - PI * axis).max(), np.abs(phi + PI * axis).max()) < 1e-12
    np.testing.assert_allclose(so3_exp(phi), rot, rtol=0, atol=1e-12)
    T = pose(rot, [1.0, -2.0, 0.5])
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, rtol=0, atol=1e-12)
    assert rotation_angle(rot) == pytest.approx(PI, abs=1e-12)


def test_near_pi_log_keeps_the_sign_of_the_skew_part():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for angle in (PI - 0.2, PI - 1e-4, PI - 1e-8):
        for sign in (1.0, -1.0):
            phi = so3_log(axis_angle_rotation(sign * axis, angle))
            np.testing.assert_allclose(phi, sign * angle * axis, rtol=0, atol=1e-7)


# --------------------------------------------------------------------------- shapes and types


def test_batch_shapes_match_elementwise_results():
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(2, 3, 6))
    T = se3_exp(xi)
    assert T.shape == (2, 3, 4, 4)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(T[i, j], se3_exp(xi[i, j]), rtol=0, atol=1e-15)
    assert se3_log(T).shape == (2, 3, 6)
    assert se3_adjoint(T).shape == (2, 3, 6, 6)
    assert so3_log(T[..., :3, :3]).shape == (2, 3, 3)
    assert rotation_angle(T).shape == (2, 3)
    assert se3_compose(T, T[0]).shape == (2, 3, 4, 4)  # broadcasting
    assert se3_exp(np.zeros((0, 6))).shape == (0, 4, 4)


def test_dtype_device_and_input_kinds():
    xi32 = torch.tensor([0.1, 0.2, 0.3, 0.01, -0.02, 0.5], dtype=torch.float32)
    assert se3_exp(xi32).dtype == torch.float32
    assert se3_log(se3_exp(xi32)).dtype == torch.float32
    from_np32 = se3_exp(xi32.numpy())
    assert isinstance(from_np32, np.ndarray) and from_np32.dtype == np.float64
    from_list = so3_exp([0.0, 0.0, 0.5])
    assert isinstance(from_list, np.ndarray) and from_list.dtype == np.float64
    mixed = se3_compose(se3_exp(xi32), np.eye(4))  # a tensor argument makes a tensor result
    assert isinstance(mixed, torch.Tensor) and mixed.dtype == torch.float32


@pytest.mark.parametrize("fn, shape", [(se3_exp, (5,)), (se3_log, (3, 4)), (so3_exp, (6,)),
                                       (so3_log, (4, 4)), (se3_inverse, (3, 3)),
                                       (relative_poses, (4, 4))])
def test_wrong_shapes_are_refused(fn, shape):
    with pytest.raises(ValueError, match="shape"):
        fn(np.zeros(shape))


# --------------------------------------------------------------------------- gradients

ROT_AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
GRAD_POINTS = {
    "generic": np.concatenate([[0.4, -1.1, 2.0], 1.3 * ROT_AXIS]),
    "identity": np.zeros(6),
    "near identity": np.concatenate([[0.4, -1.1, 2.0], 1e-8 * ROT_AXIS]),
    "near identity, no translation": np.concatenate([np.zeros(3), 1e-8 * ROT_AXIS]),
    "near pi": np.concatenate([[0.4, -1.1, 2.0], (PI - 1e-3) * ROT_AXIS]),
}


@pytest.mark.parametrize("name", GRAD_POINTS)
def test_gradcheck_se3_exp(name):
    xi = torch.tensor(GRAD_POINTS[name], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(se3_exp, (xi,))


@pytest.mark.parametrize("name", GRAD_POINTS)
def test_gradcheck_se3_log(name):
    T = torch.tensor(se3_exp(GRAD_POINTS[name]), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(se3_log, (T,))
    assert torch.autograd.gradcheck(so3_log, (T[:3, :3].detach().requires_grad_(),))


@pytest.mark.parametrize("name", GRAD_POINTS)
def test_log_exp_jacobian_is_identity(name):
    """d log(exp(xi)) / d xi = I for |phi| < pi: a known value, not a finite difference."""
    xi = torch.tensor(GRAD_POINTS[name], dtype=torch.float64)
    jac = torch.autograd.functional.jacobian(lambda x: se3_log(se3_exp(x)), xi)
    np.testing.assert_allclose(jac.numpy(), np.eye(6), rtol=0, atol=1e-8)


def test_exp_jacobian_at_identity_is_the_generators():
    jac = torch.autograd.functional.jacobian(se3_exp, torch.zeros(6, dtype=torch.float64))
    for k in range(3):  # translations
        expected = np.zeros((4, 4))
        expected[k, 3] = 1.0
        np.testing.assert_array_equal(jac[..., k].numpy(), expected)
    for k in range(3):  # rotations
        expected = np.zeros((4, 4))
        expected[:3, :3] = so3_hat(np.eye(3)[k])
        np.testing.assert_array_equal(jac[..., 3 + k].numpy(), expected)


def test_float32_gradients_are_finite_at_the_identity():
    xi = torch.zeros(6, dtype=torch.float32, requires_grad=True)
    (se3_exp(xi) * torch.arange(16.0).reshape(4, 4)).sum().backward()
    assert torch.isfinite(xi.grad).all() and xi.grad.abs().sum() > 0

    for fn, arg in [(se3_log, torch.eye(4)), (so3_log, torch.eye(3)),
                    (rotation_angle, torch.eye(3)), (so3_exp, torch.zeros(3))]:
        x = arg.clone().requires_grad_()
        fn(x).sum().backward()
        assert torch.isfinite(x.grad).all(), fn.__name__

    # The training loss shape: g = log(exp(xi) inv(T*)) evaluated where g = 0.
    target = se3_exp(torch.tensor([0.2, 0.0, 1.0, 0.01, 0.03, -0.02]))
    xi = se3_log(target).detach().requires_grad_()
    g = se3_log(se3_compose(se3_exp(xi), se3_inverse(target)))
    jac = torch.autograd.functional.jacobian(
        lambda x: se3_log(se3_compose(se3_exp(x), se3_inverse(target))), xi.detach())
    assert torch.isfinite(jac).all()
    (0.5 * (g * g).sum()).backward()
    assert torch.isfinite(xi.grad).all()

    jac = torch.autograd.functional.jacobian(lambda x: se3_log(se3_exp(x)), torch.zeros(6))
    np.testing.assert_allclose(jac.numpy(), np.eye(6), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------- float32 accuracy


@pytest.mark.parametrize("theta", [0.0, 1e-7, 1e-4, 1e-2, 0.1])
def test_float32_accuracy_near_identity(theta):
    phi = theta * ROT_AXIS
    xi = np.concatenate([[0.5, -0.25, 1.0], phi])
    T64 = se3_exp(xi)
    T32 = se3_exp(torch.tensor(xi, dtype=torch.float32))
    np.testing.assert_allclose(T32.double().numpy(), T64, rtol=0, atol=3e-7)
    xi32 = se3_log(torch.tensor(T64, dtype=torch.float32)).double().numpy()
    assert np.linalg.norm(xi32[3:] - phi) <= 1e-5 * theta  # relative to the angle, exact at 0
    np.testing.assert_allclose(xi32[:3], xi[:3], rtol=0, atol=1e-6)
    assert np.isfinite(xi32).all()


@pytest.mark.parametrize("gap", [0.3, 1e-3, 1e-5, 0.0])
def test_float32_accuracy_near_pi(gap):
    angle = PI - gap
    rot = axis_angle_rotation(ROT_AXIS, angle)
    T64 = pose(rot, [0.5, -0.25, 1.0])
    xi32 = se3_log(torch.tensor(T64, dtype=torch.float32))
    assert torch.isfinite(xi32).all()
    phi = xi32[3:].double().numpy()
    if gap > 0:
        np.testing.assert_allclose(phi, angle * ROT_AXIS, rtol=0, atol=2e-6)
    np.testing.assert_allclose(se3_exp(xi32).double().numpy(), T64, rtol=0, atol=3e-6)
    assert float(rotation_angle(torch.tensor(rot, dtype=torch.float32))) == pytest.approx(
        angle, abs=1e-6)


# --------------------------------------------------------------------------- real KITTI poses

KITTI_SEQUENCES = ["00", "04", "07"]  # the ground-truth files kept in tests/data


@pytest.fixture(scope="module")
def kitti_poses(real_data: Path) -> dict[str, np.ndarray]:
    folder = real_data / "kitti_gt_poses"
    return {seq: read_pose_file(folder / f"{seq}.txt").poses for seq in KITTI_SEQUENCES}


def test_kitti_relative_poses_round_trip_through_log(kitti_poses):
    """Every consecutive relative pose of KITTI 00, 04 and 07 (5.9k) survives exp(log(T))."""
    total = 0
    for seq, raw in kitti_poses.items():
        clean = project_to_so3(raw)
        T = relative_poses(clean)
        assert T.shape == (len(clean) - 1, 4, 4)
        assert np.abs(se3_exp(se3_log(T)) - T).max() < 1e-9, seq
        # The raw file rotations are orthonormal only to their 7 printed digits; log/exp
        # returns a true rotation, so the raw round trip is as close as the data allows.
        T_raw = relative_poses(raw)
        assert np.abs(se3_exp(se3_log(T_raw)) - T_raw).max() < 1e-6, seq
        # Angle against the devkit's formula acos((trace - 1) / 2).
        devkit = np.arccos(np.clip((np.trace(T[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
        np.testing.assert_allclose(rotation_angle(T), devkit, rtol=0, atol=1e-7)
        total += len(T)
    assert total == 4541 + 271 + 1101 - 3  # poses in the three files


def test_kitti_relative_poses_match_matrix_inverse(kitti_poses):
    clean = project_to_so3(kitti_poses["07"])
    expected = np.linalg.inv(clean[:-1]) @ clean[1:]
    np.testing.assert_allclose(relative_poses(clean), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seq", ["00", "07"])
def test_kitti_relative_and_integrate_are_inverses(kitti_poses, seq):
    P = project_to_so3(kitti_poses[seq])
    T = relative_poses(P)
    np.testing.assert_allclose(integrate_increments(T, start=P[0]), P, rtol=0, atol=1e-9)
    rebuilt = integrate_increments(T)  # from the identity
    np.testing.assert_array_equal(rebuilt[0], np.eye(4))
    np.testing.assert_allclose(relative_poses(rebuilt), T, rtol=0, atol=1e-9)
    # The same trajectory through its se(3) targets.
    xi = targets_from_poses(P)
    assert xi.shape == (len(P) - 1, 6)
    np.testing.assert_allclose(integrate_xi(xi, start=P[0]), P, rtol=0, atol=1e-8)


def test_kitti_trajectory_functions_on_torch(kitti_poses):
    P = project_to_so3(kitti_poses["04"])
    Pt = torch.from_numpy(P)
    T = relative_poses(Pt)
    assert isinstance(T, torch.Tensor) and T.dtype == torch.float64
    np.testing.assert_allclose(T.numpy(), relative_poses(P), rtol=0, atol=1e-12)
    xi = targets_from_poses(Pt.float())
    assert xi.dtype == torch.float32
    np.testing.assert_allclose(xi.double().numpy(), targets_from_poses(P), rtol=0, atol=1e-4)
    rebuilt = integrate_xi(targets_from_poses(Pt), start=Pt[0])
    np.testing.assert_allclose(rebuilt.numpy(), P, rtol=0, atol=1e-9)


def test_integrate_increments_batched_and_differentiable():
    xi = torch.tensor([[[0.1, 0.0, 1.0, 0.0, 0.02, 0.0]] * 3] * 2, dtype=torch.float64,
                      requires_grad=True)  # (2 batches, 3 steps, 6)
    P = integrate_xi(xi)
    assert P.shape == (2, 4, 4, 4)
    # Three equal steps = one step of three times the twist (one-parameter subgroup).
    np.testing.assert_allclose(P[0, -1].detach().numpy(), se3_exp(3 * xi[0, 0].detach().numpy()),
                               rtol=0, atol=1e-12)
    P[..., -1, :3, 3].sum().backward()
    assert torch.isfinite(xi.grad).all()
    start = se3_exp(np.array([5.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    moved = integrate_increments(se3_exp(np.zeros((2, 6))), start=start)
    np.testing.assert_allclose(moved, np.stack([start] * 3), atol=0)
