"""What the model contract refuses and what it only warns about (issue 34): a model that ignores a
frame of its pair is analysed (a warning, zero maps of that frame), a preprocess that cuts the
graph is named as the cause, damaged BatchNorm statistics are refused at load, and two models of
the same name from different folders get names of their own."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pandas as pd
import pytest
import torch

from avo_xai.errors import CheckpointError
from avo_xai.models.contract import check_contract
from avo_xai.models.protocol import as_vo_model

from helpers import cli, one_error_line, write_module

#: a recurrent model whose estimate reads only its state: the feature of the pair two steps back
STATE_ONLY = '''
import torch


class StateOnly(torch.nn.Module):
    input_size = (32, 96)
    context = "sequence"

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(3.0))

    def initial_state(self, batch, like):
        return torch.zeros(batch, 2, device=like.device)

    def step(self, pair, state):
        feature = ((pair[:, 3:] - pair[:, :3]) ** 2).mean(dim=(1, 2, 3))
        speed = self.w * state[:, 1] + 0.4
        z = torch.zeros_like(speed)
        return torch.stack([z, z, speed, z, z, z], 1), torch.stack([feature, state[:, 0]], 1)


def build():
    return StateOnly()
'''


_write, _run = write_module, cli


def _warnings(err: str) -> list[str]:
    return [ln for ln in err.replace("\r", "\n").splitlines() if ln.startswith("avo-xai: warning: ")]


class Pair(torch.nn.Module):
    """A stateless model whose speed reads the frames ``reads`` ("prev", "cur") of its pair."""

    input_size = (16, 24)
    context = "none"

    def __init__(self, reads=("prev", "cur"), preprocess=None) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(2.0))
        self.reads = reads
        if preprocess is not None:
            self.preprocess = preprocess

    def step(self, pair, state):
        parts = {"prev": pair[:, :3], "cur": pair[:, 3:]}
        speed = self.w * pair.new_ones(len(pair)) + sum((parts[k] ** 2).mean(dim=(1, 2, 3)) for k in self.reads)
        z = torch.zeros_like(speed)
        return torch.stack([z, z, speed, z, z, z], 1), None


# ----------------------------------------------------------------------------- item 3: frames a model ignores


def test_a_state_only_recurrent_model_runs_through_trust_lags(tmp_path, kitti_mini, capsys):
    spec = f"python:{_write(tmp_path, 'stateonly.py', STATE_ONLY)}"
    out = tmp_path / "trust"
    rc = _run("trust", "--seq", "06", "--frames", "4:6", "--kitti-root", kitti_mini, "--models", spec,
              "--checks", "input_dependence,lags", "--lags", "2", "--steps", "4", "--no-cache", "--out", out)
    err = capsys.readouterr().err
    assert rc == 0, err
    (line,) = _warnings(err)
    assert "stateonly.py:build" in line and "either frame of the pair" in line and "will be zero" in line, line
    trust = pd.read_csv(out / "trust.csv")
    assert {"input_dependence", "lags"} <= set(trust["check"])
    share = trust[(trust["check"] == "lags") & (trust["metric"] == "share")].set_index("stage")["value"]
    assert share[2] == pytest.approx(1.0, abs=1e-3)  # what it reads: the pair two steps back
    assert (out / "lags.csv").is_file() and (out / "input_dependence.csv").is_file()


def test_a_model_that_reads_no_frame_gets_zero_maps(tmp_path, kitti_mini, capsys):
    spec = f"python:{_write(tmp_path, 'stateonly.py', STATE_ONLY)}"
    out = tmp_path / "sal"
    rc = _run("saliency", "--seq", "06", "--frames", "4:6", "--kitti-root", kitti_mini, "--models", spec,
              "--steps", "4", "--no-cache", "--out", out)
    assert rc == 0, capsys.readouterr().err
    maps = sorted(out.rglob("0000*.npz"))
    assert len(maps) == 2
    for path in maps:
        with np.load(path) as z:
            arrays = [z[k] for k in z.files if z[k].dtype.kind == "f" and z[k].ndim >= 2]
        assert arrays and all(np.all(a == 0) for a in arrays)


@pytest.mark.parametrize("reads, unread, words", [
    (("cur",), ("t-1",), "frame t-1 of the pair (the step does not read it); its attribution maps of frame t-1"),
    (("prev",), ("t",), "frame t of the pair (the step does not read it)"),
    ((), ("t-1", "t"), "either frame of the pair"),
])
def test_the_contract_warns_for_a_frame_the_step_ignores(reads, unread, words):
    model = as_vo_model(Pair(reads), "pair.py:build")
    with pytest.warns(UserWarning, match=r"pair\.py:build: xi has no gradient w\.r\.t\. ") as caught:
        report = check_contract(model, "pair.py:build")
    assert report.unread_frames == unread
    assert len(caught) == 1 and words in str(caught[0].message), str(caught[0].message)


def test_the_contract_stays_quiet_for_a_model_that_reads_both_frames():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert check_contract(as_vo_model(Pair(), "pair"), "pair").unread_frames == ()


def test_a_nan_gradient_stays_an_error():
    class NanGradient(Pair):
        def step(self, pair, state):  # xi is finite, the gradient of sqrt at 0 is not
            xi, _ = super().step(pair, state)
            return xi + torch.sqrt(0.0 * pair).mean(dim=(1, 2, 3))[:, None], None

    with pytest.raises(CheckpointError, match="NaN or infinite gradient w.r.t. frame t-1"):
        check_contract(as_vo_model(NanGradient(), "nan"), "nan")


# ----------------------------------------------------------------------------- item 10: preprocess cuts the graph


@pytest.mark.parametrize("preprocess", [lambda im: im.detach() - 0.5, lambda im: torch.round(im * 4) / 4,
                                        lambda im: torch.from_numpy(im.detach().numpy() - 0.5)],
                         ids=["detach", "round", "numpy"])
def test_a_preprocess_that_cuts_the_graph_is_named(preprocess):
    with pytest.raises(CheckpointError, match="pp: preprocess cuts the autograd graph") as err:
        check_contract(as_vo_model(Pair(preprocess=preprocess), "pp"), "pp")
    assert "step" not in str(err.value).split("preprocess cuts")[0]


def test_a_preprocess_that_cuts_the_graph_is_one_line_in_the_cli(tmp_path, kitti_mini, capsys):
    body = STATE_ONLY.replace("    def initial_state", "    def preprocess(self, images):\n"
                              "        return images.detach() - 0.5\n\n    def initial_state")
    body = body.replace("speed = self.w * state[:, 1] + 0.4", "speed = self.w * feature + 0.4")
    spec = f"python:{_write(tmp_path, 'cut.py', body)}"
    rc = _run("loss", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models", spec,
              "--out", tmp_path / "out")
    line = one_error_line(capsys.readouterr().err)
    assert rc == 1 and "cut.py:build: preprocess cuts the autograd graph" in line, line
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- item 5: BatchNorm statistics at load


def _corrupt_zoo(tmp_path, key: str, index: int, value: float):
    from avo_xai.models.vonet import zoo

    path = tmp_path / "avo-copy.pt"
    shutil.copyfile(zoo.WEIGHTS_DIR / zoo.ZOO["avo"], path)
    payload = torch.load(path, map_location="cpu", weights_only=True)
    payload["state_dict"][key].view(-1)[index] = value
    torch.save(payload, path)
    return path


@pytest.mark.parametrize("key, value, words", [
    ("encoder.conv3.1.running_var", -0.5, "BatchNorm layer encoder.conv3.1 has a negative running_var (-0.5 in "
                                          "channel 5 of"),
    ("encoder.conv3.1.running_var", float("inf"), "BatchNorm layer encoder.conv3.1 has a NaN or infinite "
                                                  "running_var (channel 5 of"),
    ("encoder.conv2.1.running_mean", float("nan"), "BatchNorm layer encoder.conv2.1 has a NaN or infinite "
                                                   "running_mean (channel 5 of"),
])
def test_damaged_batchnorm_statistics_of_a_zoo_checkpoint_are_refused_at_load(key, value, words, tmp_path):
    from avo_xai.models.vonet.checkpoint import load_checkpoint

    path = _corrupt_zoo(tmp_path, key, 5, value)
    with pytest.raises(CheckpointError, match="damaged or was edited") as err:
        load_checkpoint(path)
    assert str(err.value).startswith(f"{path}: {words}"), str(err.value)


def test_a_negative_running_var_is_one_line_before_any_work(tmp_path, kitti_mini, capsys):
    path = _corrupt_zoo(tmp_path, "encoder.conv3.1.running_var", 5, -0.5)
    out = tmp_path / "sal"
    rc = _run("saliency", "--seq", "06", "--frames", "4:5", "--kitti-root", kitti_mini, "--models", path,
              "--steps", "4", "--no-cache", "--out", out)
    line = one_error_line(capsys.readouterr().err)
    assert rc == 1 and f"{path}: BatchNorm layer encoder.conv3.1 has a negative running_var" in line, line
    assert "baseline" not in line and not out.exists()


def _md2_folder(folder, seed: int = 0):
    """A monodepth2 weights folder of a ResNet-10 pose network (random weights)."""
    from avo_xai.models._resnet import PoseDecoder, ResnetEncoder, ResNetLayout

    torch.manual_seed(seed)
    layout = ResNetLayout((1, 1, 1, 1), False, in_channels=6)
    folder.mkdir(parents=True)
    torch.save(ResnetEncoder(layout, normalise=True).state_dict(), folder / "pose_encoder.pth")
    torch.save(PoseDecoder(layout.stage_channels[-1], 2).state_dict(), folder / "pose.pth")
    return folder


def _negative_var(path, key: str) -> None:
    obj = torch.load(path, map_location="cpu", weights_only=True)
    state = obj.get("state_dict", obj)
    state[key][0] = -1.0
    torch.save(obj, path)


def test_a_negative_running_var_of_every_family_is_refused_at_load(tmp_path):
    from avo_xai.models._resnet import ResNetLayout
    from avo_xai.models.deepvo_pytorch import LAYERS, DeepVOPytorchNet
    from avo_xai.models.families.sc_sfmlearner import PoseResNet
    from avo_xai.models.registry import load_model

    md2 = _md2_folder(tmp_path / "md2")
    _negative_var(md2 / "pose_encoder.pth", "encoder.bn1.running_var")
    sc = tmp_path / "exp_pose.pth.tar"
    torch.save({"epoch": 1, "state_dict": PoseResNet(ResNetLayout((1, 1, 1, 1), False, 6)).state_dict()}, sc)
    _negative_var(sc, "encoder.encoder.layer2.0.bn2.running_var")
    dvo = tmp_path / "deepvo.pth"
    torch.save(DeepVOPytorchNet((64, 64), hidden=4, widths=(2,) * len(LAYERS)).state_dict(), dvo)
    _negative_var(dvo, "conv3.1.running_var")
    user = _write(tmp_path, "bn.py", '''
        import torch
        from torch import nn


        class Net(nn.Module):
            input_size = (16, 24)
            context = "none"

            def __init__(self):
                super().__init__()
                self.bn = nn.BatchNorm2d(6)
                self.bn.running_var[2] = -1.0

            def step(self, pair, state):
                speed = self.bn(pair).mean(dim=(1, 2, 3))
                z = torch.zeros_like(speed)
                return torch.stack([z, z, speed, z, z, z], 1), None


        def build():
            return Net().eval()
        ''')
    cases = {f"monodepth2:{md2}:32x96": f"{md2 / 'pose_encoder.pth'}: BatchNorm layer encoder.bn1",
             f"sc-sfmlearner:{sc}:32x96": f"{sc}: BatchNorm layer encoder.encoder.layer2.0.bn2",
             f"deepvo-pytorch:{dvo}:64x64": f"{dvo}: BatchNorm layer conv3.1",
             f"python:{user}": "bn.py:build: BatchNorm layer module.bn"}
    for spec, words in cases.items():
        with pytest.raises(CheckpointError, match="negative running_var") as err:
            load_model(spec)
        assert str(err.value).startswith(words), str(err.value)


# ----------------------------------------------------------------------------- item 5: same names, other folders


def test_two_monodepth2_folders_of_one_name_get_names_of_their_own(tmp_path):
    from avo_xai.cli._analysis import load_models

    a = _md2_folder(tmp_path / "runs" / "a" / "weights_19", seed=1)
    b = _md2_folder(tmp_path / "runs" / "b" / "weights_19", seed=2)
    loaded = load_models([f"monodepth2:{a}:32x96", f"monodepth2:{b}:32x96"])
    assert list(loaded) == ["monodepth2:a_weights_19", "monodepth2:b_weights_19"]
    assert loaded["monodepth2:a_weights_19"][1].path == a
    # deeper: the first folder that differs, and every suffix of the same depth
    c = _md2_folder(tmp_path / "x" / "a" / "weights_19", seed=3)
    assert list(load_models([f"monodepth2:{a}:32x96", f"monodepth2:{c}:32x96"])) == [
        "monodepth2:runs_a_weights_19", "monodepth2:x_a_weights_19"]


def test_the_same_monodepth2_folder_twice_is_still_refused(tmp_path):
    from avo_xai.cli._analysis import load_models

    a = _md2_folder(tmp_path / "a" / "weights_19")
    with pytest.raises(CheckpointError, match=r"--models names monodepth2:weights_19 twice \(.* are the same model\); "
                                              "give each model once"):
        load_models([f"monodepth2:{a}:32x96", f"monodepth2:{a}/../weights_19/:32x96"])


def test_two_python_models_of_one_file_name_run_side_by_side(tmp_path, kitti_mini, capsys, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    body = STATE_ONLY.replace("speed = self.w * state[:, 1] + 0.4", "speed = self.w * feature + 0.4")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = _write(tmp_path / "a", "net.py", body)
    second = _write(tmp_path / "b", "net.py", body.replace("torch.tensor(3.0)", "torch.tensor(5.0)"))
    out = tmp_path / "loss"
    rc = _run("loss", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
              f"python:{first},python:{second}", "--out", out)
    assert rc == 0, capsys.readouterr().err
    names = set(pd.read_csv(next(out.rglob("*.csv")))["model"])
    assert names == {"python:a_net", "python:b_net"}
