"""DeepVO-pytorch (ChiWeiHsiao) checkpoints: layout, protocol adapter, pose convention, loader.

The checkpoints here are built at 64x192 with narrow widths so that they stay small; they are
written to tmp_path. The expected values follow the repository's own code paths (model.py's
forward, data_helper.py's labels, test.py's composition), written out independently here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from avo_xai.errors import CheckpointError
from avo_xai.geometry import integrate_xi, targets_from_poses
from avo_xai.models.deepvo_pytorch import (
    DEFAULT_INPUT_SIZE,
    WINDOW,
    DeepVOPytorch,
    DeepVOPytorchNet,
    _size_hint,
    answers_like_test_py,
    encoder_grid,
    euler_to_matrix,
    load_deepvo_pytorch,
    parse_deepvo_pytorch_spec,
    pose_matrix,
)
from avo_xai.models.protocol import VOModel, as_vo_model

SIZE = (64, 192)
SMALL = dict(hidden=16, widths=(8, 8, 16, 16, 16, 16, 32, 32, 32))


# -- helpers written from the repository's code, independent of the module under test ----------------
def _rx(a):
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _ry(a):
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _helper_euler_from_matrix(m):
    """helper.py's euler_from_matrix (axes i=2, j=0, k=1, no repetition, rotating frame)."""
    i, j, k = 2, 0, 1
    cy = math.hypot(m[i, i], m[j, i])
    ax, ay, az = math.atan2(m[k, j], m[k, k]), math.atan2(-m[k, i], cy), math.atan2(m[j, i], m[i, i])
    return az, ay, ax  # frame=1 swaps the first and last


def _helper_euler_angles_to_rotation_matrix(theta):
    """helper.py's eulerAnglesToRotationMatrix: Rz @ Ry @ Rx of [x, y, z]."""
    return _rz(theta[2]) @ _ry(theta[1]) @ _rx(theta[0])


def _pose(vec):
    """(angles about y, x, z; translation) -> 4x4, the convention's R = Ry Rx Rz."""
    p = np.eye(4)
    p[:3, :3] = _ry(vec[0]) @ _rx(vec[1]) @ _rz(vec[2])
    p[:3, 3] = vec[3:6]
    return p


def _test_py_answer(outputs):
    """test.py's loop over per-frame network outputs (N-1, 6): the first window's steps as they
    are, then each later window's last step, rotated by the yaw of the answer before."""
    answer = [[0.0] * 6]
    first, later = outputs[:WINDOW - 1], outputs[WINDOW - 1:]
    for pose in first.copy():
        for i in range(len(pose)):
            pose[i] += answer[-1][i]
        answer.append(pose.tolist())
    for last_pose in later.copy():
        ang = _helper_euler_angles_to_rotation_matrix([0, answer[-1][0], 0])
        last_pose[3:] = ang.dot(last_pose[3:])
        for i in range(len(last_pose)):
            last_pose[i] += answer[-1][i]
        last_pose[0] = (last_pose[0] + np.pi) % (2 * np.pi) - np.pi
        answer.append(last_pose.tolist())
    return np.array(answer)


def _small_net(seed: int = 0, size=SIZE) -> DeepVOPytorchNet:
    torch.manual_seed(seed)
    net = DeepVOPytorchNet(size, **SMALL)
    g = torch.Generator().manual_seed(seed + 1)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):  # trained-looking statistics, not the identity
            n = m.num_features
            m.running_mean.copy_(0.2 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.weight.data.copy_(1 + 0.2 * torch.randn(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))
            m.num_batches_tracked.fill_(1234)
    with torch.no_grad():  # outputs of a driving scale: angles ~0.1 rad, translation ~1 m
        net.linear.weight.mul_(3.0)
        net.linear.bias.copy_(torch.tensor([0.15, -0.05, 0.08, 0.3, -0.1, 1.2]))
    return net.eval()


@pytest.fixture()
def saved(tmp_path):
    net = _small_net()
    path = tmp_path / "t00_im64x192.model.train"
    torch.save(net.state_dict(), path)
    return net, path


def _frames(batch: int, t: int, seed: int = 3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(batch, t, 3, *SIZE, generator=g)


def _run_window(model: DeepVOPytorch, pre: torch.Tensor):
    """natives (B, T-1, 12) of one window through the adapter's step from its initial state."""
    state = model.initial_state(len(pre), pre)
    natives = []
    for j in range(1, pre.shape[1]):
        native, state = model.step(torch.cat([pre[:, j - 1], pre[:, j]], dim=1), state)
        natives.append(native)
    return torch.stack(natives, dim=1)


# -- layout --------------------------------------------------------------------------------------------
def test_layout_has_the_repositorys_keys_and_shapes_at_the_default_size():
    with torch.device("meta"):  # 150 M parameters: shapes only
        net = DeepVOPytorchNet()
    sd = net.state_dict()
    assert not any(k.startswith("conv6_1") for k in sd)
    assert {"conv1.0.weight", "conv1.1.weight", "conv1.1.bias", "conv1.1.running_mean", "conv1.1.running_var",
            "conv1.1.num_batches_tracked", "rnn.weight_ih_l0", "rnn.weight_hh_l1", "rnn.bias_ih_l1",
            "linear.weight", "linear.bias"} <= set(sd)
    assert "conv1.0.bias" not in sd  # Conv2d(bias=False) before BatchNorm
    assert tuple(sd["conv1.0.weight"].shape) == (64, 6, 7, 7)
    assert tuple(sd["conv6.0.weight"].shape) == (1024, 512, 3, 3)
    assert encoder_grid(DEFAULT_INPUT_SIZE) == (3, 10)
    assert tuple(sd["rnn.weight_ih_l0"].shape) == (4000, 1024 * 3 * 10)
    assert tuple(sd["linear.weight"].shape) == (6, 1000)
    assert len(sd) == 9 * 6 + 8 + 2


@pytest.mark.parametrize("size", [(64, 192), (70, 200), (184, 608)])
def test_encoder_grid_is_the_encoders_output_size(size):
    net = DeepVOPytorchNet(size, **SMALL).eval()
    x = torch.zeros(1, 6, *size)
    out = x
    for name in ("conv1", "conv2", "conv3", "conv3_1", "conv4", "conv4_1", "conv5", "conv5_1", "conv6"):
        out = getattr(net, name)(out)
    assert tuple(out.shape[2:]) == encoder_grid(size)
    assert net.lstm_input == out[0].numel() == net.rnn.input_size


# -- the protocol adapter ------------------------------------------------------------------------------
def test_loaded_model_meets_the_protocol(saved):
    net, path = saved
    model, card = load_deepvo_pytorch(path, SIZE)
    assert isinstance(model, VOModel) and as_vo_model(model) is model
    assert model.context.kind == "window" and model.context.window == WINDOW == 6
    assert model.input_size == SIZE and not model.training and not model.train().training
    assert card.kind == "deepvo-pytorch" and card.input_size == SIZE and card.target_cov is None
    assert card.provenance["hidden"] == 16 and card.provenance["widths"] == list(SMALL["widths"])
    from avo_xai._fs import sha256_of

    assert card.sha256 == sha256_of(path)
    h, c, cum = model.initial_state(3, torch.zeros(1))
    assert h.shape == c.shape == (3, 2, 16) and cum.shape == (3, 6) and not h.any()


def test_step_over_a_window_equals_the_layouts_forward(saved):
    net, path = saved
    model, _ = load_deepvo_pytorch(path, SIZE)
    images = _frames(2, WINDOW)
    pre = model.preprocess(images.flatten(0, 1)).view_as(images)
    with torch.no_grad():
        expected = net(pre)  # (2, 5, 6), model.py's forward on the same frames
        natives = _run_window(model, pre)
    assert natives.shape == (2, WINDOW - 1, 12)
    torch.testing.assert_close(natives[..., :6], expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(natives[..., 6:], expected.cumsum(dim=1), atol=1e-5, rtol=1e-5)
    assert expected[..., 3:].abs().max() > 0.1  # a real output, not a degenerate zero


def test_to_xi_composes_back_to_the_window_relative_pose(saved):
    _, path = saved
    model, _ = load_deepvo_pytorch(path, SIZE)
    images = _frames(1, WINDOW, seed=5)
    with torch.no_grad():
        natives = _run_window(model, model.preprocess(images[0])[None])[0].double()
    xi = torch.stack([model.to_xi(natives[j:j + 1], None if j == 0 else natives[j - 1:j])[0]
                      for j in range(len(natives))])
    poses = integrate_xi(xi.numpy())
    cum = natives[:, 6:].numpy()  # the window sums to_xi reads (float32 sums, see the test above)
    for j in range(len(natives)):
        np.testing.assert_allclose(poses[j + 1], _pose(cum[j]), atol=1e-9)
    # the translation of a later step is rotated out of the window's first frame: not raw
    assert not np.allclose(xi[-1, :3].numpy(), natives[-1, 3:6].numpy(), atol=1e-3)


def test_to_xi_recovers_the_motion_behind_data_helpers_labels():
    """Labels made as data_helper.py makes them from a yaw-only drive (where Euler differences
    are exact) whose window does not start at the origin: to_xi gives the true motion."""
    rng = np.random.default_rng(7)
    yaw = 0.7 + np.cumsum(rng.uniform(-0.2, 0.2, WINDOW))
    yaw[3] = yaw[2] + 0.3
    poses = np.stack([np.eye(4)] * WINDOW)
    for k in range(WINDOW):
        poses[k, :3, :3] = _ry(yaw[k])
        poses[k, :3, 3] = [5.0, -0.4, 12.0] + np.cumsum(rng.normal(0, 0.5, (WINDOW, 3)), axis=0)[k]
    # preprocess.py: [theta, t, R.flatten()]; data_helper.py's __getitem__ on that window
    rows = np.array([np.concatenate([_helper_euler_from_matrix(p[:3, :3]), p[:3, 3], p[:3, :3].ravel()])
                     for p in poses])
    seq, r0t = rows[:, :6].copy(), rows[0, 6:].reshape(3, 3).T
    seq[1:] = seq[1:] - seq[0]
    for g in seq[1:]:
        g[3:] = r0t.dot(g[3:])
    seq[2:] = seq[2:] - seq[1:-1]
    for g in seq[1:]:
        g[0] = g[0] - 2 * np.pi if g[0] > np.pi else (g[0] + 2 * np.pi if g[0] < -np.pi else g[0])
    labels = torch.from_numpy(seq[1:])  # what the network is trained to output, steps 1..5
    natives = torch.cat([labels, labels.cumsum(dim=0)], dim=1)
    model = DeepVOPytorch(DeepVOPytorchNet(SIZE, **SMALL))
    xi = torch.cat([model.to_xi(natives[j:j + 1], None if j == 0 else natives[j - 1:j])
                    for j in range(len(natives))])
    np.testing.assert_allclose(xi.numpy(), targets_from_poses(poses), atol=1e-9)


def test_euler_convention_inverts_helpers_euler_from_matrix():
    rng = np.random.default_rng(1)
    for angles in rng.uniform(-1.2, 1.2, (20, 3)):
        rot = euler_to_matrix(torch.from_numpy(angles)).numpy()
        np.testing.assert_allclose(_helper_euler_from_matrix(rot), angles, atol=1e-12)
    vec = torch.tensor([0.3, -0.2, 0.1, 1.0, 2.0, 3.0], dtype=torch.float64)
    np.testing.assert_allclose(pose_matrix(vec).numpy(), _pose(vec.numpy()), atol=1e-12)


def test_trajectory_is_test_pys_composition():
    rng = np.random.default_rng(11)
    n = 14
    raw = np.column_stack([rng.uniform(0.6, 0.9, n), rng.normal(0, 0.05, (n, 2)), rng.normal(0, 1, (n, 3))])
    natives = np.concatenate([raw, np.cumsum(raw, axis=0)], axis=1)  # the sum is not read
    start = _pose([0.4, 0.1, -0.2, 10.0, 1.0, -3.0])
    model = DeepVOPytorch(DeepVOPytorchNet(SIZE, **SMALL))
    got = model.trajectory(np.zeros((n, 6)), natives, start)
    answer = _test_py_answer(raw.copy())
    assert got.shape == (n + 1, 4, 4) and len(answer) == n + 1
    assert np.abs(answer[WINDOW:, 0]).max() <= np.pi < np.abs(answer[1:WINDOW, 0]).max()  # wrapped later
    np.testing.assert_allclose(got, np.stack([start @ _pose(a) for a in answer]), atol=1e-9)
    # the rows of result/out_XX.txt themselves, wrapped angles included
    np.testing.assert_allclose(answers_like_test_py(natives), answer, atol=1e-12)
    np.testing.assert_allclose(answers_like_test_py(raw), answer, atol=1e-12)


def test_window_context_pass_gives_test_pys_windows(saved):
    """The engine's window pass: frame t's native is the last step of the window ending at t
    (the first window's steps for t < 6), so trajectory() reproduces test.py end to end."""
    from avo_xai.inference.frames import FrameStack
    from avo_xai.inference.recurrent import run_context

    net, path = saved
    model, _ = load_deepvo_pytorch(path, SIZE)
    n = 10
    data = (np.random.default_rng(2).random((n, 3, *SIZE)) * 255).astype(np.uint8)
    stack = FrameStack(sequence=None, frames=range(n), size=SIZE, data=data)
    ctx = run_context(model, stack, batch=3)
    pre = model.preprocess(stack.images(0, n))
    with torch.no_grad():
        outputs = [net(pre[None, :WINDOW])[0, t - 1] if t < WINDOW else net(pre[None, t - WINDOW + 1:t + 1])[0, -1]
                   for t in range(1, n)]
    outputs = torch.stack(outputs)
    torch.testing.assert_close(ctx.native[:, :6], outputs, atol=1e-5, rtol=1e-5)
    got = model.trajectory(ctx.xi.numpy(), ctx.native.numpy(), np.eye(4))
    expected = np.stack([_pose(a) for a in _test_py_answer(outputs.double().numpy())])
    np.testing.assert_allclose(got, expected, atol=1e-4)


def test_attribution_gradients_reach_the_images(saved):
    _, path = saved
    model, _ = load_deepvo_pytorch(path, SIZE)
    images = _frames(1, 3, seed=9)[0].requires_grad_(True)
    pre = model.preprocess(images)
    state = model.initial_state(1, pre)
    first, state = model.step(torch.cat([pre[0:1], pre[1:2]], dim=1), state)
    state = tuple(s.detach() for s in state)  # held fixed, as the engine does
    native, _ = model.step(torch.cat([pre[1:2], pre[2:3]], dim=1), state)
    model.to_xi(native, first.detach()).sum().backward()
    assert images.grad is not None and torch.isfinite(images.grad).all()
    assert images.grad[0].abs().sum() == 0 and images.grad[1:].abs().sum() > 0


def test_preprocess_is_minus_half_then_params_mean_and_std():
    model = DeepVOPytorch(DeepVOPytorchNet(SIZE, **SMALL))
    img = torch.tensor([0.0, 0.5, 1.0, 0.25]).view(1, 1, 2, 2).repeat(1, 3, 1, 1)
    out = model.preprocess(img.double())
    # ((v - 0.5) - mean_c) / std_c with params.py's img_means / img_stds, by hand
    expected = np.array([
        [-2.6431816889613735, -0.7280481574760673, 1.1870853740092389, -1.6856149232187205],
        [-2.5329233705321976, -0.5896148816943620, 1.3536936071434735, -1.5612691261132798],
        [-2.4105814009632325, -0.4236019829100824, 1.5633774351430674, -1.4170916919366572]])
    np.testing.assert_allclose(out[0].reshape(3, 4).numpy(), expected, rtol=1e-6)


# -- the loader ----------------------------------------------------------------------------------------
def test_wrapped_prefixed_and_old_files_load_the_same(saved, tmp_path):
    net, path = saved
    ref, _ = load_deepvo_pytorch(path, SIZE)
    sd = net.state_dict()
    variants = {
        "wrapped": {"state_dict": sd, "epoch": 3},
        "model_key": {"model": sd},
        "dataparallel": {f"module.{k}": v for k, v in sd.items()},
        "pytorch040": {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")},
    }
    pre = ref.preprocess(_frames(1, 3)[0])
    pair = torch.cat([pre[0:1], pre[1:2]], dim=1)
    with torch.no_grad():
        want, _ = ref.step(pair, ref.initial_state(1, pair))
    for name, obj in variants.items():
        p = tmp_path / f"{name}.pth"
        torch.save(obj, p)
        model, card = load_deepvo_pytorch(p, SIZE)
        with torch.no_grad():
            got, _ = model.step(pair, model.initial_state(1, pair))
        torch.testing.assert_close(got, want, atol=0, rtol=0)
    assert card.provenance["filled_num_batches_tracked"] is True


@pytest.mark.parametrize("change, key", [
    ("drop", "conv4_1.1.running_var"),
    ("extra", "conv6_1.0.weight"),
    ("shape", "conv4_1.1.running_var"),
    ("shape", "linear.weight"),
    ("nan", "rnn.weight_hh_l1"),
])
def test_strict_keys_shapes_and_values(saved, tmp_path, change, key):
    net, _ = saved
    sd = dict(net.state_dict())
    if change == "drop":
        del sd[key]
    elif change == "extra":
        sd[key] = torch.zeros(3)
    elif change == "shape":
        sd[key] = torch.ones(sd[key].shape[0] - 1, *sd[key].shape[1:])
    else:
        sd[key] = sd[key].clone()
        sd[key][0, 0] = float("nan")
    p = tmp_path / "bad.pth"
    torch.save(sd, p)
    with pytest.raises(CheckpointError) as err:
        load_deepvo_pytorch(p, SIZE)
    msg = str(err.value)
    assert key in msg and str(p) in msg and "\n" not in msg


def test_a_file_of_another_input_size_names_its_size(saved):
    _, path = saved
    with pytest.raises(CheckpointError) as err:
        load_deepvo_pytorch(path)  # saved at 64x192, loaded at the default 184x608
    msg = str(err.value)
    assert "rnn.weight_ih_l0" in msg and "64x192" in msg and f"deepvo-pytorch:{path}:HxW" in msg
    assert "184x608" in msg and "\n" not in msg
    # and the other way round: a 30720-wide LSTM input is params.py's 184x608 (or 150x600 ...)
    assert "184x608" in _size_hint(1024 * 3 * 10, 1024, SIZE)
    assert "not a DeepVO-pytorch" in _size_hint(1000, 1024, SIZE)


def test_files_that_are_not_a_state_dict(tmp_path, saved):
    net, _ = saved
    cases = {
        "missing.pth": None,
        "optimizer.pth": {"state": {}, "param_groups": []},
        "module.pth": net,  # torch.save(model): refused by weights_only
        "garbage.pth": b"not a torch file",
    }
    for name, obj in cases.items():
        p = tmp_path / name
        if isinstance(obj, bytes):
            p.write_bytes(obj)
        elif obj is not None:
            torch.save(obj, p)
        with pytest.raises(CheckpointError) as err:
            load_deepvo_pytorch(p, SIZE)
        assert str(p) in str(err.value) and "\n" not in str(err.value)


def test_parse_spec(tmp_path):
    assert parse_deepvo_pytorch_spec("deepvo-pytorch:/m/a.model") == (tmp_path.__class__("/m/a.model"), (184, 608))
    path, size = parse_deepvo_pytorch_spec("deepvo-pytorch:/m/a.model:64x192")
    assert str(path) == "/m/a.model" and size == (64, 192)
    assert parse_deepvo_pytorch_spec("deepvo-pytorch:C:/w/a.pth:96X320")[1] == (96, 320)
    assert str(parse_deepvo_pytorch_spec("deepvo-pytorch:C:/w/a.pth")[0]) == "C:/w/a.pth"
    for bad in ("deepvo-pytorch:", "deepvo-pytorch:a.pth:184x", "deepvo-pytorch:a.pth:0x608"):
        with pytest.raises(CheckpointError):
            parse_deepvo_pytorch_spec(bad)
