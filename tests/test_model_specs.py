"""Every command that takes --models accepts the three kinds: avo-xai checkpoints, DeepVO-pytorch
state_dicts and a user's own Python file; --device is checked before any work."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from avo_xai.attribution.result import FrameAttribution
from avo_xai.cli.main import main
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.deepvo_pytorch import DeepVOPytorchNet, load_deepvo_pytorch

SIZE = (64, 192)

USER_MODEL = '''
import torch


class Speedometer(torch.nn.Module):
    """No state: forward speed from the brightness change inside one box of the pair."""

    input_size = (32, 104)
    context = "none"

    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor(4.0))

    def step(self, pair, state):
        a, b = pair[:, :3, 8:20, 40:70], pair[:, 3:, 8:20, 40:70]
        speed = self.scale * ((b - a) ** 2).mean(dim=(1, 2, 3)) + 0.5
        zeros = torch.zeros_like(speed)
        return torch.stack([zeros, zeros, speed, zeros, zeros, zeros], dim=1), None


def build():
    return Speedometer()


def not_a_module():
    return 3
'''


@pytest.fixture(scope="module")
def user_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("user") / "speedometer.py"
    path.write_text(USER_MODEL)
    return path


@pytest.fixture(scope="module")
def deepvo_pytorch_file(tmp_path_factory):
    torch.manual_seed(0)
    net = DeepVOPytorchNet(SIZE, hidden=16, widths=(8, 8, 8, 8, 8, 8, 8, 8, 8)).eval()
    with torch.no_grad():
        net.linear.bias.copy_(torch.tensor([0.01, 0.0, 0.0, 0.0, 0.0, 1.0]))
    path = tmp_path_factory.mktemp("dvp") / "deepvo.model.train"
    torch.save(net.state_dict(), path)
    return path


def _run(*args) -> int:
    return main([str(a) for a in args])


def test_user_model_file_runs_saliency_and_loss(user_model, kitti_mini, tmp_path, capsys):
    spec = f"python:{user_model}"
    out = tmp_path / "sal"
    assert _run("saliency", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models", spec,
                "--steps", "8", "--no-cache", "--device", "cpu", "--out", out) == 0, capsys.readouterr().err
    manifest = json.loads((out / "manifest.json").read_text())
    (record,) = manifest["checkpoints"].values()
    assert record["kind"] == "python" and record["path"] == str(user_model) and len(record["sha256"]) == 64
    cur = FrameAttribution.load(out / "python:speedometer" / "000004.npz").cur
    inside = np.abs(cur[:, 8:20, 40:70]).sum()
    assert inside > 0 and np.abs(cur).sum() == pytest.approx(inside, rel=1e-3)  # only the box matters
    loss_out = tmp_path / "loss"
    assert _run("loss", "--seq", "06", "--frames", "3:8", "--kitti-root", kitti_mini, "--models", spec,
                "--out", loss_out) == 0, capsys.readouterr().err
    assert (loss_out / "loss.csv").is_file()


def test_deepvo_pytorch_checkpoint_evaluates_as_its_test_script(deepvo_pytorch_file, kitti_mini, tmp_path, capsys):
    spec = f"deepvo-pytorch:{deepvo_pytorch_file}:64x192"
    out = tmp_path / "ev"
    assert _run("evaluate", "--seq", "06", "--kitti-root", kitti_mini, "--models", spec, "--out", out) == 0, \
        capsys.readouterr().err
    written = np.loadtxt(out / "deepvo-pytorch:deepvo.model" / "06.txt").reshape(-1, 3, 4)
    model, _ = load_deepvo_pytorch(deepvo_pytorch_file, SIZE)
    seq = KittiOdometry(kitti_mini).sequence("06")
    stack = FrameStack.load(seq, range(seq.n_frames), SIZE, progress=False)
    ctx = run_context(model, stack, keep_states=False)
    expected = model.trajectory(ctx.xi.double().numpy(), ctx.native.double().numpy(), seq.poses[0])
    np.testing.assert_allclose(written, expected[:, :3], atol=1e-5)
    sal = tmp_path / "sal"
    assert _run("saliency", "--seq", "06", "--frames", "7:9", "--kitti-root", kitti_mini, "--models", spec,
                "--steps", "8", "--no-cache", "--out", sal) == 0, capsys.readouterr().err


@pytest.mark.parametrize("spec, words", [
    ("python:{dir}/missing.py", ["missing.py does not exist"]),
    ("python:{user}:nothing", ["has no function nothing()"]),
    ("python:{user}:not_a_module", ["returned a int, not a torch.nn.Module"]),
    ("python:{dir}/broken.py", ["importing", "broken.py failed (SyntaxError"]),
    ("deepvo-pytorch:{dir}/missing.pt", ["missing.pt"]),
    ("deepvo-pytorch:{dvp}:64x19x", ["64x19x"]),
    ("deepvo-pytorch:{dvp}", ["rnn.weight_ih_l0 takes 24 inputs", ":HxW with that size"]),  # saved at 64x192, loaded at 184x608
])
def test_bad_model_specs_are_one_line_errors(spec, words, user_model, deepvo_pytorch_file, kitti_mini, tmp_path,
                                             capsys):
    (tmp_path / "broken.py").write_text("def build(:\n")
    spec = spec.format(dir=tmp_path, user=user_model, dvp=deepvo_pytorch_file)
    out = tmp_path / "out"
    rc = _run("loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models", spec, "--out", out)
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("avo-xai: error:") and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err
    assert not out.exists()


@pytest.mark.parametrize("command", [
    ["saliency", "--seq", "06"], ["loss", "--seq", "06"], ["consistency", "--seq", "06"],
    ["evaluate", "--seq", "06"], ["train", "--model", "deepvo", "--config", "tiny", "--train-seqs", "06"],
])
def test_device_cuda_without_cuda_fails_cleanly(command, kitti_mini, tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the refusal is for machines without it")
    out = tmp_path / ("x.pt" if command[0] == "train" else "x")
    rc = _run(*command, "--kitti-root", kitti_mini, "--device", "cuda", "--out", out)
    err = capsys.readouterr().err
    assert rc == 1 and "--device cuda: this machine has no CUDA device" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_device_cpu_gives_the_results_of_the_default(tiny_checkpoints, kitti_mini, tmp_path, capsys):
    base = ["saliency", "--seq", "06", "--frames", "4:6", "--kitti-root", kitti_mini, "--models",
            tiny_checkpoints["avo"], "--steps", "4", "--no-cache"]
    assert _run(*base, "--out", tmp_path / "a") == 0
    assert _run(*base, "--device", "cpu", "--out", tmp_path / "b") == 0
    for f in ("000004.npz", "000005.npz"):
        a = np.load(tmp_path / "a" / "avo:avo-tiny" / f)
        b = np.load(tmp_path / "b" / "avo:avo-tiny" / f)
        assert all(np.array_equal(a[k], b[k]) for k in a.files if k != "scalars")
