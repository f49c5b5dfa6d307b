"""monodepth2 and SC-SfMLearner pose networks (issue 26): layouts, conventions, evaluate, IG and
strict loading.

The weight files are built here with random weights (and, for the closed-form checks, a head
whose weights are zero and whose bias is a known, asymmetric motion) and written to tmp paths.
The expected values follow the repositories' own code, written out independently here: the
torchvision ResNet's keys and a functional forward of it (resnet_encoder.py, pose_decoder.py,
PoseResNet.py), monodepth2's rot_from_axisangle / transformation_from_parameters (layers.py),
SC-SfMLearner's euler2mat / pose_vec2mat (inverse_warp.py) and test_vo.py's composition.
"""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pandas as pd
import pytest
import torch
import torch.nn.functional as F

from avo_xai.cli.main import main
from avo_xai.errors import CheckpointError
from avo_xai.geometry import targets_from_poses
from avo_xai.geometry.se3 import se3_exp

SIZE = (64, 192)
SPEC_SIZE = f"{SIZE[0]}x{SIZE[1]}"
#: saliency runs at a quarter of the pixels: IG's 64 steps there cost what 16 cost at SIZE
SAL_SIZE = (32, 96)
#: BatchNorm biases of the random layouts: most ReLUs on, so that IG's path integrand is smooth
#: enough for 64 Gauss-Legendre steps to be complete within 2 % (random ReLU nets are jagged)
BN_SHIFT = 0.5
#: the method and trust runs check that everything runs, at the least pixels a ResNet keeps (layer4 1x2)
TINY = "16x48"
#: known motions the zero-weight heads output (times 100 in the bias: the decoder scales by 0.01)
MD2_FRAME0 = (0.05, -0.12, 0.03, 0.4, -0.1, 1.5)  # axis-angle, translation
MD2_FRAME1 = (-0.2, 0.3, 0.1, -1.0, 0.5, -2.0)  # the frame the trainer does not read
SC_VEC = (0.4, -0.1, 1.5, 0.05, -0.12, 0.03)  # translation, Euler x y z


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """One torch thread for this module: its networks are small (16x48 to 64x192), where a second
    thread gains little, and a busy machine makes each op wait for it; restored afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# -- torchvision's ResNet, written out from its definition -------------------------------------------
def _resnet_shapes(prefix: str, blocks, bottleneck: bool, in_ch: int = 6, classes: int = 1000) -> dict:
    """{key: shape} of torchvision's resnet state_dict (BasicBlock / Bottleneck v1.5)."""
    shapes = {}

    def bn(name, c):
        shapes.update({f"{name}.weight": (c,), f"{name}.bias": (c,), f"{name}.running_mean": (c,),
                       f"{name}.running_var": (c,), f"{name}.num_batches_tracked": ()})

    shapes[f"{prefix}conv1.weight"] = (64, in_ch, 7, 7)
    bn(f"{prefix}bn1", 64)
    exp = 4 if bottleneck else 1
    c_in = 64
    for k, (planes, n) in enumerate(zip((64, 128, 256, 512), blocks), start=1):
        for j in range(n):
            b = f"{prefix}layer{k}.{j}"
            stride = 2 if (k > 1 and j == 0) else 1
            if bottleneck:
                shapes[f"{b}.conv1.weight"] = (planes, c_in, 1, 1)
                bn(f"{b}.bn1", planes)
                shapes[f"{b}.conv2.weight"] = (planes, planes, 3, 3)
                bn(f"{b}.bn2", planes)
                shapes[f"{b}.conv3.weight"] = (planes * 4, planes, 1, 1)
                bn(f"{b}.bn3", planes * 4)
            else:
                shapes[f"{b}.conv1.weight"] = (planes, c_in, 3, 3)
                bn(f"{b}.bn1", planes)
                shapes[f"{b}.conv2.weight"] = (planes, planes, 3, 3)
                bn(f"{b}.bn2", planes)
            if j == 0 and (stride != 1 or c_in != planes * exp):
                shapes[f"{b}.downsample.0.weight"] = (planes * exp, c_in, 1, 1)
                bn(f"{b}.downsample.1", planes * exp)
            c_in = planes * exp
    shapes[f"{prefix}fc.weight"] = (classes, c_in)
    shapes[f"{prefix}fc.bias"] = (classes,)
    return shapes


def _decoder_shapes(prefix: str, c_last: int, frames: int) -> dict:
    return {f"{prefix}net.0.weight": (256, c_last, 1, 1), f"{prefix}net.0.bias": (256,),
            f"{prefix}net.1.weight": (256, 256, 3, 3), f"{prefix}net.1.bias": (256,),
            f"{prefix}net.2.weight": (256, 256, 3, 3), f"{prefix}net.2.bias": (256,),
            f"{prefix}net.3.weight": (6 * frames, 256, 1, 1), f"{prefix}net.3.bias": (6 * frames,)}


def _random_weights(shapes: dict, seed: int) -> dict:
    """Trained-looking random values: He-scaled convs, BatchNorm statistics that are not the identity."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for key, shape in shapes.items():
        if key.endswith("num_batches_tracked"):
            out[key] = torch.tensor(1234)
        elif key.endswith("running_var"):
            out[key] = 0.6 + 0.8 * torch.rand(shape, generator=g)
        elif key.endswith("running_mean"):
            out[key] = 0.1 * torch.randn(shape, generator=g)
        elif ".bn" in key or ".downsample.1." in key:
            base = 1.0 if key.endswith("weight") else BN_SHIFT
            out[key] = base + 0.1 * torch.randn(shape, generator=g)
        elif len(shape) == 1:
            out[key] = 0.05 * torch.randn(shape, generator=g)
        else:
            fan_in = math.prod(shape[1:])
            out[key] = torch.randn(shape, generator=g) * math.sqrt(1.0 / fan_in)
    return out


def _set_head(sd: dict, prefix: str, bias, zero: bool, seed: int = 5) -> None:
    """The last conv: zero weights (a known output: 0.01 * bias) or small ones (input-dependent)."""
    w = sd[f"{prefix}net.3.weight"]
    g = torch.Generator().manual_seed(seed)
    sd[f"{prefix}net.3.weight"] = torch.zeros_like(w) if zero else 0.3 * torch.randn(w.shape, generator=g)
    sd[f"{prefix}net.3.bias"] = 100.0 * torch.tensor(bias, dtype=torch.float32)


# -- the forward pass, functionally, from the state_dict -----------------------------------------------
def _bn(x, sd, name):
    return F.batch_norm(x, sd[f"{name}.running_mean"], sd[f"{name}.running_var"], sd[f"{name}.weight"],
                        sd[f"{name}.bias"], training=False, eps=1e-5)


def _ref_last_feature(sd: dict, prefix: str, x: torch.Tensor) -> torch.Tensor:
    """layer4's output of torchvision's ResNet on x (float64)."""
    sd = {k: v.double() for k, v in sd.items() if k.startswith(prefix)}
    x = F.relu(_bn(F.conv2d(x, sd[f"{prefix}conv1.weight"], stride=2, padding=3), sd, f"{prefix}bn1"))
    x = F.max_pool2d(x, 3, 2, 1)
    for k in (1, 2, 3, 4):
        j = 0
        while f"{prefix}layer{k}.{j}.conv1.weight" in sd:
            b = f"{prefix}layer{k}.{j}"
            stride = 2 if (k > 1 and j == 0) else 1
            if f"{b}.conv3.weight" in sd:
                out = F.relu(_bn(F.conv2d(x, sd[f"{b}.conv1.weight"]), sd, f"{b}.bn1"))
                out = F.relu(_bn(F.conv2d(out, sd[f"{b}.conv2.weight"], stride=stride, padding=1), sd, f"{b}.bn2"))
                out = _bn(F.conv2d(out, sd[f"{b}.conv3.weight"]), sd, f"{b}.bn3")
            else:
                out = F.relu(_bn(F.conv2d(x, sd[f"{b}.conv1.weight"], stride=stride, padding=1), sd, f"{b}.bn1"))
                out = _bn(F.conv2d(out, sd[f"{b}.conv2.weight"], padding=1), sd, f"{b}.bn2")
            skip = x
            if f"{b}.downsample.0.weight" in sd:
                skip = _bn(F.conv2d(x, sd[f"{b}.downsample.0.weight"], stride=stride), sd, f"{b}.downsample.1")
            x = F.relu(out + skip)
            j += 1
    return x


def _ref_decoder(sd: dict, prefix: str, feat: torch.Tensor) -> torch.Tensor:
    """pose_decoder.py's forward, (B, 6 * frames) before the view."""
    w = {k: v.double() for k, v in sd.items() if k.startswith(prefix)}
    out = F.relu(F.conv2d(feat, w[f"{prefix}net.0.weight"], w[f"{prefix}net.0.bias"]))
    out = F.relu(F.conv2d(out, w[f"{prefix}net.1.weight"], w[f"{prefix}net.1.bias"], padding=1))
    out = F.relu(F.conv2d(out, w[f"{prefix}net.2.weight"], w[f"{prefix}net.2.bias"], padding=1))
    out = F.conv2d(out, w[f"{prefix}net.3.weight"], w[f"{prefix}net.3.bias"])
    return 0.01 * out.mean(3).mean(2)


def _ref_md2(enc: dict, dec: dict, images_prev, images_cur) -> tuple[np.ndarray, np.ndarray]:
    """monodepth2's pose network on RGB in [0, 1]: (axisangle, translation), each (B, frames, 1, 3)."""
    x = torch.cat([images_prev, images_cur], 1).double()
    x = (x - 0.45) / 0.225  # resnet_encoder.py
    out = _ref_decoder(dec, "", _ref_last_feature(enc, "encoder.", x))
    out = out.view(-1, out.shape[1] // 6, 1, 6)
    return out[..., :3].numpy(), out[..., 3:].numpy()


def _ref_sc(sd: dict, images_prev, images_cur) -> np.ndarray:
    """PoseResNet's forward on frames normalised outside, (B, 6)."""
    norm = [(im.double() - 0.45) / 0.225 for im in (images_prev, images_cur)]
    feat = _ref_last_feature(sd, "encoder.encoder.", torch.cat(norm, 1))
    return _ref_decoder(sd, "decoder.", feat).view(-1, 6).numpy()


# -- the repositories' pose conventions ----------------------------------------------------------------
def _md2_rot_from_axisangle(vec) -> np.ndarray:
    """layers.py rot_from_axisangle, 1e-7 included."""
    vec = np.asarray(vec, dtype=np.float64)
    angle = np.linalg.norm(vec)
    x, y, z = vec / (angle + 1e-7)
    ca, sa = math.cos(angle), math.sin(angle)
    c = 1 - ca
    return np.array([[x * x * c + ca, x * y * c - z * sa, z * x * c + y * sa],
                     [x * y * c + z * sa, y * y * c + ca, y * z * c - x * sa],
                     [z * x * c - y * sa, y * z * c + x * sa, z * z * c + ca]])


def _md2_transformation(axisangle, translation, invert: bool = False) -> np.ndarray:
    """layers.py transformation_from_parameters."""
    r = np.eye(4)
    r[:3, :3] = _md2_rot_from_axisangle(axisangle)
    t = np.asarray(translation, dtype=np.float64).copy()
    if invert:
        r = r.T
        t = -t
    tm = np.eye(4)
    tm[:3, 3] = t
    return r @ tm if invert else tm @ r


def _sc_euler2mat(angle) -> np.ndarray:
    """inverse_warp.py euler2mat: xmat @ ymat @ zmat."""
    x, y, z = angle
    zmat = np.array([[math.cos(z), -math.sin(z), 0], [math.sin(z), math.cos(z), 0], [0, 0, 1]])
    ymat = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    xmat = np.array([[1, 0, 0], [0, math.cos(x), -math.sin(x)], [0, math.sin(x), math.cos(x)]])
    return xmat @ ymat @ zmat


def _sc_pose_vec2mat(vec) -> np.ndarray:
    """inverse_warp.py pose_vec2mat (euler), made 4x4 as test_vo.py does."""
    m = np.eye(4)
    m[:3, :3] = _sc_euler2mat(vec[3:6])
    m[:3, 3] = vec[:3]
    return m


def _compose(start: np.ndarray, mats) -> np.ndarray:
    """test_vo.py: global_pose = global_pose @ np.linalg.inv(pose_mat)."""
    poses = [start]
    for m in mats:
        poses.append(poses[-1] @ np.linalg.inv(m))
    return np.stack(poses)


# -- the files --------------------------------------------------------------------------------------
def _md2_weights(blocks=(2, 2, 2, 2), bottleneck=False, frames=2, zero_head=False, seed=0):
    enc = _random_weights(_resnet_shapes("encoder.", blocks, bottleneck), seed)
    dec = _random_weights(_decoder_shapes("", 2048 if bottleneck else 512, frames), seed + 1)
    _set_head(dec, "", (MD2_FRAME0 + MD2_FRAME1)[:6 * frames], zero_head)
    return enc, dec


def _write_md2(folder, enc, dec):
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(enc, folder / "pose_encoder.pth")
    torch.save(dec, folder / "pose.pth")
    return folder


def _sc_weights(blocks=(2, 2, 2, 2), bottleneck=False, zero_head=False, seed=10):
    sd = _random_weights(_resnet_shapes("encoder.encoder.", blocks, bottleneck), seed)
    sd |= _random_weights(_decoder_shapes("decoder.", 2048 if bottleneck else 512, 1), seed + 1)
    _set_head(sd, "decoder.", SC_VEC, zero_head)
    return sd


def _write_sc(path, sd, **extra):
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"epoch": 7, "state_dict": sd} | extra, path)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """ResNet-18 layouts of both families: random (input-dependent) and with a known motion."""
    root = tmp_path_factory.mktemp("pose_families")
    enc, dec = _md2_weights()
    _, dec_known = _md2_weights(zero_head=True)
    sc, sc_known = _sc_weights(), _sc_weights(zero_head=True)
    return {
        "md2": (_write_md2(root / "md2_random", enc, dec), enc, dec),
        "md2_known": (_write_md2(root / "md2_known", enc, dec_known), enc, dec_known),
        "sc": (_write_sc(root / "sc" / "exp_pose_model_best.pth.tar", sc), sc),
        "sc_known": (_write_sc(root / "sc_known" / "exp_pose_known.pth.tar", sc_known), sc_known),
    }


def _spec(family: str, path, size: str = SPEC_SIZE) -> str:
    return f"{'monodepth2' if family.startswith('md2') else 'sc-sfmlearner'}:{path}:{size}"


def _load(spec: str):
    from avo_xai.models.registry import load_model

    return load_model(spec)


def _images(n: int, seed: int = 3) -> torch.Tensor:
    return torch.rand(n, 3, *SIZE, generator=torch.Generator().manual_seed(seed))


def _run(*args) -> int:
    return main([str(a) for a in args])


# -- layout --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("depth", [18, 34, 50, 101, 152])
def test_resnet_has_torchvisions_keys_and_shapes(depth):
    from avo_xai.models._resnet import NAMED_DEPTHS, ResnetEncoder, ResNetLayout

    blocks, bottleneck = NAMED_DEPTHS[depth]
    with torch.device("meta"):  # shapes only
        enc = ResnetEncoder(ResNetLayout.named(depth, in_channels=6), normalise=True)
    got = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert got == _resnet_shapes("encoder.", blocks, bottleneck)
    assert enc.num_ch_enc == ((64, 256, 512, 1024, 2048) if bottleneck else (64, 64, 128, 256, 512))
    if depth == 18:
        assert len(got) == 122  # torchvision's resnet18().state_dict() has 122 entries


@pytest.mark.parametrize("blocks, bottleneck, name", [
    ((2, 2, 2, 2), False, "resnet18"), ((3, 4, 6, 3), False, "resnet34"), ((3, 4, 6, 3), True, "resnet50"),
    ((3, 4, 23, 3), True, "resnet101"), ((3, 8, 36, 3), True, "resnet152"), ((1, 1, 1, 1), False, "resnet10"),
    ((1, 2, 1, 1), True, "resnet17")])
def test_depth_is_read_from_the_keys(blocks, bottleneck, name, tmp_path):
    from avo_xai.models._resnet import layout_from_keys

    shapes = _resnet_shapes("encoder.encoder.", blocks, bottleneck)
    state = {k: torch.empty(s, device="meta") for k, s in shapes.items()}
    layout = layout_from_keys(state, "encoder.encoder.", tmp_path / "f.pth", "test")
    assert (layout.blocks, layout.bottleneck, layout.name, layout.in_channels) == (blocks, bottleneck, name, 6)
    gap = {k: v for k, v in state.items() if not k.startswith("encoder.encoder.layer3.0.")}
    if blocks[2] > 1:  # the keys skip block 0 of layer3: named, not guessed
        with pytest.raises(CheckpointError, match=r"missing encoder\.encoder\.layer3\.0\.conv1\.weight"):
            layout_from_keys(gap, "encoder.encoder.", tmp_path / "f.pth", "test")
    else:  # layer3 has no block at all
        with pytest.raises(CheckpointError, match=r"no encoder\.encoder\.layer3\.\* weights"):
            layout_from_keys(gap, "encoder.encoder.", tmp_path / "f.pth", "test")


def test_families_are_registered_from_the_package():
    from avo_xai.models.registry import (
        BUILTIN_FAMILIES,
        families,
        family_for,
        model_files,
    )

    assert "avo_xai.models.families" in BUILTIN_FAMILIES
    names = {f.name for f in families()}
    assert {"monodepth2", "sc-sfmlearner"} <= names
    assert family_for("monodepth2:/w/m").name == "monodepth2"
    assert family_for("sc-sfmlearner:/w/p.tar").name == "sc-sfmlearner"
    assert [str(p) for p in model_files("monodepth2:/w/weights_19:64x192")] == ["/w/weights_19"]
    assert [str(p) for p in model_files("sc-sfmlearner:/w/p.tar")] == ["/w/p.tar"]
    assert family_for("monodepth2:x").conventions["motion"].startswith("M^-1")


def test_parse_specs():
    from avo_xai.models.families.monodepth2 import parse_monodepth2_spec
    from avo_xai.models.families.sc_sfmlearner import parse_sc_sfmlearner_spec

    assert parse_monodepth2_spec("monodepth2:/m/weights_19")[1] == (192, 640)
    assert parse_sc_sfmlearner_spec("sc-sfmlearner:/m/p.tar")[1] == (256, 832)
    path, size = parse_monodepth2_spec("monodepth2:C:/m/w:96X320")
    assert str(path) == "C:/m/w" and size == (96, 320)
    for bad in ("monodepth2:", "monodepth2:/m:64x", "sc-sfmlearner:/p:0x832"):
        with pytest.raises(CheckpointError):
            (parse_monodepth2_spec if bad.startswith("mono") else parse_sc_sfmlearner_spec)(bad)


# -- the adapters: the layouts' forward and conventions ----------------------------------------------------
def test_monodepth2_step_is_its_forward_and_to_xi_its_convention(files):
    folder, enc, dec = files["md2"]
    model, card = _load(_spec("md2", folder))
    assert model.context.kind == "none" and model.initial_state(2, torch.zeros(1)) is None
    assert model.input_size == SIZE and not model.training and not model.train().training
    assert card.kind == "monodepth2" and card.arch == "monodepth2-resnet18" and card.path == folder
    prov = card.provenance
    assert prov["resnet"] == "resnet18" and prov["frames_predicted"] == 2 and prov["frame_used"] == 0
    assert prov["normalisation"].startswith("(x - 0.45) / 0.225") and prov["output_scale"] == 0.01
    json.dumps(prov)  # a manifest can hold it
    im = _images(4)
    with torch.no_grad():
        native, state = model.step(torch.cat([model.preprocess(im[:3]), model.preprocess(im[1:])], 1), None)
        axisangle, translation = model(torch.cat([im[:3], im[1:]], 1))
        xi = model.to_xi(native)
    assert state is None
    ref_aa, ref_t = _ref_md2(enc, dec, im[:3], im[1:])
    np.testing.assert_allclose(axisangle.numpy(), ref_aa, atol=1e-5)
    np.testing.assert_allclose(translation.numpy(), ref_t, atol=1e-5)
    np.testing.assert_allclose(native.numpy(), np.concatenate([ref_aa[:, 0, 0], ref_t[:, 0, 0]], 1), atol=1e-5)
    motion = np.stack([np.linalg.inv(_md2_transformation(a, t)) for a, t in zip(ref_aa[:, 0, 0], ref_t[:, 0, 0])])
    np.testing.assert_allclose(se3_exp(xi.double()).numpy(), motion, atol=1e-5)
    assert np.ptp(ref_t[:, 0, 0], axis=0).max() > 1e-4  # the output depends on the frames


def test_sc_sfmlearner_step_is_its_forward_and_to_xi_its_convention(files):
    path, sd = files["sc"]
    model, card = _load(_spec("sc", path))
    assert model.context.kind == "none" and not model.train().training
    assert card.kind == "sc-sfmlearner" and card.arch == "sc-sfmlearner-resnet18"
    assert card.provenance["epoch"] == 7 and card.provenance["order"].startswith("translation")
    json.dumps(card.provenance)
    im = _images(4, seed=8)
    pre = model.preprocess(im)
    np.testing.assert_allclose(pre.numpy(), ((im.double() - 0.45) / 0.225).numpy(), atol=1e-6)
    with torch.no_grad():
        native, _ = model.step(torch.cat([pre[:3], pre[1:]], 1), None)
        own = model(pre[:3], pre[1:])
        xi = model.to_xi(native)
    ref = _ref_sc(sd, im[:3], im[1:])
    np.testing.assert_allclose(own.numpy(), ref, atol=1e-5)
    np.testing.assert_allclose(native.numpy(), ref, atol=1e-5)
    motion = np.stack([np.linalg.inv(_sc_pose_vec2mat(v)) for v in ref])
    np.testing.assert_allclose(se3_exp(xi.double()).numpy(), motion, atol=1e-5)


def _alternatives(family: str, vec) -> dict[str, np.ndarray]:
    """What a wrong reading of the layout's six numbers would give as the motion t-1 -> t."""
    vec = np.asarray(vec, dtype=np.float64)
    if family == "md2":
        right = np.linalg.inv(_md2_transformation(vec[:3], vec[3:]))
        rot, shift = np.eye(4), np.eye(4)
        rot[:3, :3], shift[:3, 3] = _md2_rot_from_axisangle(vec[:3]), vec[3:]
        return {"right": right, "not inverted": _md2_transformation(vec[:3], vec[3:]),
                "translation first": np.linalg.inv(_md2_transformation(vec[3:], vec[:3])),
                "R @ T instead of T @ R": np.linalg.inv(rot @ shift),
                "frame 1": np.linalg.inv(_md2_transformation(MD2_FRAME1[:3], MD2_FRAME1[3:]))}
    zyx = np.eye(4)
    x, y, z = vec[3:]
    zyx[:3, :3] = _sc_euler2mat((0, 0, z)) @ _sc_euler2mat((0, y, 0)) @ _sc_euler2mat((x, 0, 0))
    zyx[:3, 3] = vec[:3]
    return {"right": np.linalg.inv(_sc_pose_vec2mat(vec)), "not inverted": _sc_pose_vec2mat(vec),
            "angles first": np.linalg.inv(_sc_pose_vec2mat(np.r_[vec[3:], vec[:3]])),
            "Rz Ry Rx": np.linalg.inv(zyx)}


@pytest.mark.parametrize("family, vec", [("md2_known", MD2_FRAME0), ("sc_known", SC_VEC)])
def test_a_known_output_gives_the_closed_form_motion(files, family, vec):
    model, _ = _load(_spec(family, files[family][0]))
    pair = torch.cat([model.preprocess(_images(2)[:1]), model.preprocess(_images(2)[1:])], 1)
    with torch.no_grad():
        native, _ = model.step(pair, None)
    np.testing.assert_allclose(native[0].numpy(), vec, atol=1e-6)
    got = se3_exp(model.to_xi(native.double())[0]).numpy()
    options = _alternatives(family.split("_")[0], vec)
    np.testing.assert_allclose(got, options.pop("right"), atol=1e-6)  # float32 outputs
    for name, wrong in options.items():  # every misreading is far from it: the check above tells them apart
        assert np.abs(wrong - got).max() > 1e-3, name  # 1000 times the tolerance


@pytest.mark.parametrize("family", ["md2_known", "sc_known"])
def test_to_xi_is_the_motion_behind_the_training_convention(files, family, kitti_mini):
    """Outputs made from real KITTI poses as each trainer's supervision reads them (monodepth2:
    M = inv(inv(P0) P1) as evaluate_pose.py's gt_local_poses; SC: pose_mat = inv(inv(P0) P1), so
    that test_vo.py's global @ inv(pose_mat) is P1): to_xi gives the ground truth's motion."""
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.geometry.se3 import so3_log

    poses = KittiOdometry(kitti_mini).sequence("06").poses[:6]
    want = targets_from_poses(poses)
    natives = []
    for p0, p1 in itertools.pairwise(poses):
        m = np.linalg.inv(np.linalg.inv(p0) @ p1)
        if family == "md2_known":  # M = T(t) R: t is M's translation column
            natives.append(np.r_[so3_log(m[:3, :3]), m[:3, 3]])
        else:  # R = Rx Ry Rz: x = atan2(-R12, R22), y = asin(R02), z = atan2(-R01, R00)
            r = m[:3, :3]
            natives.append(np.r_[m[:3, 3], math.atan2(-r[1, 2], r[2, 2]), math.asin(r[0, 2]),
                                 math.atan2(-r[0, 1], r[0, 0])])
    model, _ = _load(_spec(family, files[family][0]))
    xi = model.to_xi(torch.tensor(np.array(natives))).numpy()
    np.testing.assert_allclose(xi, want, atol=1e-9)
    assert np.abs(want[:, 2]).min() > 0.3  # a real drive forward, not a still camera


def test_gradients_reach_both_frames(files):
    for family in ("md2", "sc"):
        model, _ = _load(_spec(family, files[family][0], f"{SAL_SIZE[0]}x{SAL_SIZE[1]}"))
        im = torch.rand(2, 3, *SAL_SIZE, generator=torch.Generator().manual_seed(4)).requires_grad_(True)
        pre = model.preprocess(im)
        native, _ = model.step(torch.cat([pre[:1], pre[1:]], 1), None)
        model.to_xi(native).norm().backward()
        assert torch.isfinite(im.grad).all() and im.grad[0].abs().sum() > 0 and im.grad[1].abs().sum() > 0


def test_resnet50_layouts_are_told_apart_from_the_keys(tmp_path):
    enc, dec = _md2_weights(blocks=(3, 4, 6, 3), bottleneck=True, frames=1, seed=20)
    model, card = _load(f"monodepth2:{_write_md2(tmp_path / 'md2_50', enc, dec)}:32x96")
    assert card.arch == "monodepth2-resnet50" and card.provenance["bottleneck"] is True
    assert card.provenance["frames_predicted"] == 1
    im = torch.rand(2, 3, 32, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        native, _ = model.step(torch.cat([im[:1], im[1:]], 1), None)
    aa, t = _ref_md2(enc, dec, im[:1], im[1:])
    np.testing.assert_allclose(native[0].numpy(), np.r_[aa[0, 0, 0], t[0, 0, 0]], atol=1e-5)
    # the same encoder's keys under SC-SfMLearner's names
    sc = {f"encoder.{k}": v for k, v in enc.items()} | {f"decoder.{k}": v for k, v in dec.items()}
    model, card = _load(f"sc-sfmlearner:{_write_sc(tmp_path / 'sc50.pth.tar', sc)}:32x96")
    assert card.arch == "sc-sfmlearner-resnet50" and card.provenance["resnet_blocks"] == [3, 4, 6, 3]


def test_trajectories_compose_as_the_test_scripts(files):
    rng = np.random.default_rng(3)
    natives = np.column_stack([rng.normal(0, 0.05, (9, 3)), rng.normal(0, 0.5, (9, 3)) + [0, 0, 1.2]])
    start = np.eye(4)
    start[:3, 3] = [3.0, -1.0, 7.0]
    start[:3, :3] = _md2_rot_from_axisangle([0.1, 0.7, -0.05])
    md2, _ = _load(_spec("md2", files["md2"][0]))
    got = md2.trajectory(np.zeros((9, 6)), natives, start)
    # monodepth2 adds 1e-7 to the angle before it takes the axis; the exact exponential differs by ~1e-7 a step
    np.testing.assert_allclose(got, _compose(start, [_md2_transformation(n[:3], n[3:]) for n in natives]), atol=1e-5)
    sc, _ = _load(_spec("sc", files["sc"][0]))
    got = sc.trajectory(np.zeros((9, 6)), natives, start)
    np.testing.assert_allclose(got, _compose(start, [_sc_pose_vec2mat(n) for n in natives]), atol=1e-9)


# -- through the CLI: evaluate, saliency, trust -------------------------------------------------------
def _reference_trajectory(family: str, entry, frames: torch.Tensor, start: np.ndarray) -> np.ndarray:
    if family.startswith("md2"):
        _, enc, dec = entry
        aa, t = _ref_md2(enc, dec, frames[:-1], frames[1:])
        return _compose(start, [_md2_transformation(a, b) for a, b in zip(aa[:, 0, 0], t[:, 0, 0])])
    return _compose(start, [_sc_pose_vec2mat(v) for v in _ref_sc(entry[1], frames[:-1], frames[1:])])


@pytest.mark.parametrize("family", ["md2", "sc"])
def test_evaluate_writes_the_families_own_composition(files, family, kitti_mini, tmp_path, capsys):
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack

    known = f"{family}_known"
    out = tmp_path / "ev"
    specs = f"{_spec(family, files[family][0])},{_spec(known, files[known][0])}"
    assert _run("evaluate", "--seq", "06", "--kitti-root", kitti_mini, "--models", specs, "--out", out) == 0, \
        capsys.readouterr().err
    seq = KittiOdometry(kitti_mini).sequence("06")
    frames = FrameStack.load(seq, range(seq.n_frames), SIZE, progress=False).images(0, seq.n_frames)
    names = {"md2": "monodepth2:md2_random", "md2_known": "monodepth2:md2_known",
             "sc": "sc-sfmlearner:exp_pose_model_best.pth", "sc_known": "sc-sfmlearner:exp_pose_known.pth"}
    for fam in (family, known):
        written = np.loadtxt(out / names[fam] / "06.txt").reshape(-1, 3, 4)
        expected = _reference_trajectory(fam, files[fam], frames, seq.poses[0])
        assert written.shape == (16, 3, 4)
        np.testing.assert_allclose(written, expected[:, :3], atol=1e-4)
    # the known motion, composed by hand, and what the misreadings would have written
    options = _alternatives("md2" if family == "md2" else "sc", MD2_FRAME0 if family == "md2" else SC_VEC)
    written = np.loadtxt(out / names[known] / "06.txt").reshape(-1, 3, 4)
    for name, motion in options.items():
        by_hand = np.stack([seq.poses[0] @ np.linalg.matrix_power(motion, k) for k in range(16)])[:, :3]
        if name == "right":
            np.testing.assert_allclose(written, by_hand, atol=1e-4)
        else:
            assert np.abs(written - by_hand).max() > 1e-2, name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics  # the metrics were computed against the poses


@pytest.mark.parametrize("family", ["md2", "sc"])
def test_saliency_runs_and_ig_is_complete(files, family, kitti_mini, tmp_path, capsys):
    from avo_xai.attribution.result import FrameAttribution
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack

    out = tmp_path / "sal"
    spec = _spec(family, files[family][0], f"{SAL_SIZE[0]}x{SAL_SIZE[1]}")
    assert _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models", spec,
                "--steps", "64", "--no-cache", "--out", out) == 0, capsys.readouterr().err
    comp = pd.read_csv(out / "completeness.csv")
    assert list(comp["frame"]) == [3, 4]
    assert (comp["completeness"] < 0.02).all(), comp  # sum(attr) = F(x) - F(baseline), within 2 %
    assert (comp["F(x)"] - comp["F(baseline)"]).abs().min() > 1e-3  # ... of a difference that is not zero
    # F(x) is the norm of the translation of the motion the layout's own forward gives
    seq = KittiOdometry(kitti_mini).sequence("06")
    frames = FrameStack.load(seq, range(5), SAL_SIZE, progress=False).images(0, 5)
    poses = _reference_trajectory(family, files[family], frames, np.eye(4))
    motion = [np.linalg.inv(poses[t - 1]) @ poses[t] for t in (3, 4)]
    trans = [float(np.linalg.norm(targets_from_poses(np.stack([np.eye(4), m]))[0, :3])) for m in motion]
    np.testing.assert_allclose(comp["F(x)"], trans, rtol=1e-4)
    manifest = json.loads((out / "manifest.json").read_text())
    (record,) = manifest["checkpoints"].values()
    assert record["kind"] == ("monodepth2" if family == "md2" else "sc-sfmlearner") and len(record["sha256"]) == 64
    name = comp["model"].iloc[0]
    cur = FrameAttribution.load(out / name / "000004.npz").cur
    assert cur.shape[-2:] == SAL_SIZE and np.abs(cur).sum() > 0
    assert (out / "report.html").is_file()


# -- strict loading --------------------------------------------------------------------------------
SMALL_BLOCKS = (1, 1, 1, 1)  # a "ResNet-10": the same keys per block, a quarter of ResNet-18's weights


@pytest.fixture(scope="module")
def small():
    enc, dec = _md2_weights(blocks=SMALL_BLOCKS, seed=30)
    return {"enc": enc, "dec": dec, "sc": _sc_weights(blocks=SMALL_BLOCKS, seed=40)}


def _nan(sd, key):
    sd[key] = sd[key].clone()
    sd[key].view(-1)[0] = float("nan")


def _reshape(sd, key, shape):
    sd[key] = torch.zeros(shape)


MD2_CASES = {  # name: (change to (enc, dec) or files, words the message holds, the file it names)
    "missing key": (lambda e, d: e.pop("encoder.layer2.0.bn2.running_var"), ["encoder.layer2.0.bn2.running_var",
                                                                              "missing"], "pose_encoder.pth"),
    "unexpected key": (lambda e, d: d.__setitem__("net.4.weight", torch.zeros(3)), ["net.4.weight", "unexpected"],
                       "pose.pth"),
    "wrong shape": (lambda e, d: _reshape(d, "net.1.weight", (256, 128, 3, 3)), ["net.1.weight", "(256, 128, 3, 3)"],
                    "pose.pth"),
    "head of 7": (lambda e, d: (_reshape(d, "net.3.weight", (7, 256, 1, 1)), _reshape(d, "net.3.bias", (7,))),
                  ["net.3.weight"], "pose.pth"),
    "nan weights": (lambda e, d: _nan(e, "encoder.layer3.0.conv2.weight"), ["encoder.layer3.0.conv2.weight", "NaN"],
                    "pose_encoder.pth"),
    "depth encoder": (lambda e, d: _reshape(e, "encoder.conv1.weight", (64, 3, 7, 7)), ["encoder.conv1.weight",
                                                                                        "the depth encoder"],
                      "pose_encoder.pth"),
    "non-tensor entry": (lambda e, d: e.__setitem__("epoch", 3), ["epoch", "not a tensor"], "pose_encoder.pth"),
}


@pytest.mark.parametrize("case", list(MD2_CASES))
def test_monodepth2_strict_loading(case, small, kitti_mini, tmp_path, capsys):
    change, words, culprit = MD2_CASES[case]
    enc, dec = dict(small["enc"]), dict(small["dec"])
    change(enc, dec)
    folder = _write_md2(tmp_path / "weights_19", enc, dec)
    _assert_refused(f"monodepth2:{folder}:{SPEC_SIZE}", words + [str(folder / culprit)], kitti_mini, tmp_path, capsys)


def _assert_refused(spec: str, words, kitti_mini, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    rc = _run("loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models", spec, "--out", out)
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("avo-xai: error:") and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    assert not out.exists()


def test_monodepth2_files_that_are_not_its_state_dicts(small, kitti_mini, tmp_path, capsys):
    sc = _write_sc(tmp_path / "exp_pose.pth.tar", small["sc"])
    _assert_refused(f"monodepth2:{sc}", [str(sc), "sc-sfmlearner:FILE"], kitti_mini, tmp_path, capsys)
    folder = tmp_path / "sc_in_folder"
    folder.mkdir()
    torch.save({"state_dict": small["sc"]}, folder / "pose_encoder.pth")
    torch.save(small["dec"], folder / "pose.pth")
    _assert_refused(f"monodepth2:{folder}", [str(folder / "pose_encoder.pth"), "SC-SfMLearner"], kitti_mini, tmp_path,
                    capsys)
    half = tmp_path / "half"
    half.mkdir()
    torch.save(small["enc"], half / "pose_encoder.pth")
    _assert_refused(f"monodepth2:{half}", [str(half / "pose.pth"), "does not exist"], kitti_mini, tmp_path, capsys)
    pickled = _write_md2(tmp_path / "pickled", small["enc"], small["dec"])
    torch.save(torch.nn.Conv2d(256, 6, 1), pickled / "pose.pth")  # torch.save(module): weights_only refuses it
    _assert_refused(f"monodepth2:{pickled}", [str(pickled / "pose.pth"), "weights_only"], kitti_mini, tmp_path, capsys)
    (pickled / "pose.pth").write_bytes(b"not a torch file")
    _assert_refused(f"monodepth2:{pickled}", [str(pickled / "pose.pth")], kitti_mini, tmp_path, capsys)
    _assert_refused(f"monodepth2:{tmp_path / 'nowhere'}", [str(tmp_path / "nowhere"), "does not exist"], kitti_mini,
                    tmp_path, capsys)


def test_monodepth2_accepts_its_saved_extras(small, tmp_path):
    from avo_xai.models.families.monodepth2 import load_monodepth2

    ref, _ = load_monodepth2(_write_md2(tmp_path / "plain", small["enc"], small["dec"]), SIZE)
    extras = dict(small["enc"]) | {"height": 192, "width": 640, "use_stereo": False}
    old = {k: v for k, v in small["enc"].items() if not k.endswith("num_batches_tracked")}  # PyTorch 0.4.0
    pair = torch.rand(1, 6, *SIZE, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        want, _ = ref.step(pair, None)
    for name, enc in (("extras", extras), ("old", old)):
        model, card = load_monodepth2(_write_md2(tmp_path / name, enc, small["dec"]), SIZE)
        with torch.no_grad():
            got, _ = model.step(pair, None)
        torch.testing.assert_close(got, want, atol=0, rtol=0)
    assert card.provenance["filled_num_batches_tracked"] is True and card.arch == "monodepth2-resnet10"


SC_CASES = {
    "missing key": (lambda s: s.pop("decoder.net.2.bias"), ["decoder.net.2.bias", "missing"]),
    "unexpected key": (lambda s: s.__setitem__("encoder.encoder.layer4.0.conv3.weight", torch.zeros(2048, 512, 1, 1)),
                       ["encoder.encoder.layer4.0.conv3.weight", "unexpected"]),
    "wrong shape": (lambda s: _reshape(s, "encoder.encoder.conv1.weight", (64, 6, 5, 5)),
                    ["encoder.encoder.conv1.weight", "(64, 6, 5, 5)"]),
    "two frames predicted": (lambda s: (_reshape(s, "decoder.net.3.weight", (12, 256, 1, 1)),
                                        _reshape(s, "decoder.net.3.bias", (12,))),
                             ["decoder.net.3.weight", "(6, 256, 1, 1)"]),
    "nan weights": (lambda s: _nan(s, "decoder.net.0.weight"), ["decoder.net.0.weight", "NaN"]),
    "depth network": (lambda s: _reshape(s, "encoder.encoder.conv1.weight", (64, 3, 7, 7)), ["dispnet"]),
}


@pytest.mark.parametrize("case", list(SC_CASES))
def test_sc_sfmlearner_strict_loading(case, small, kitti_mini, tmp_path, capsys):
    change, words = SC_CASES[case]
    sd = dict(small["sc"])
    change(sd)
    path = _write_sc(tmp_path / "exp_pose_model_best.pth.tar", sd)
    _assert_refused(f"sc-sfmlearner:{path}:{SPEC_SIZE}", words + [str(path)], kitti_mini, tmp_path, capsys)


def test_sc_sfmlearner_files_that_are_not_its_checkpoint(small, kitti_mini, tmp_path, capsys):
    folder = _write_md2(tmp_path / "weights_19", small["enc"], small["dec"])
    for name in ("pose_encoder.pth", "pose.pth"):
        _assert_refused(f"sc-sfmlearner:{folder / name}", [str(folder / name), "monodepth2"], kitti_mini, tmp_path,
                        capsys)
    _assert_refused(f"sc-sfmlearner:{folder}", [str(folder), "monodepth2:DIR"], kitti_mini, tmp_path, capsys)
    model, _ = _load(f"sc-sfmlearner:{_write_sc(tmp_path / 'ok.pth.tar', small['sc'])}:{SPEC_SIZE}")
    module = tmp_path / "module.pth.tar"
    torch.save(model, module)  # a pickled module, not weights: weights_only refuses it
    _assert_refused(f"sc-sfmlearner:{module}", [str(module), "weights_only"], kitti_mini, tmp_path, capsys)
    optimizer = tmp_path / "optim.pth.tar"
    torch.save({"state": {}, "param_groups": []}, optimizer)
    _assert_refused(f"sc-sfmlearner:{optimizer}", [str(optimizer), "optimizer"], kitti_mini, tmp_path, capsys)


def test_sc_sfmlearner_bare_and_dataparallel_files_load_the_same(small, tmp_path):
    from avo_xai.models.families.sc_sfmlearner import load_sc_sfmlearner

    ref, _ = load_sc_sfmlearner(_write_sc(tmp_path / "wrapped.pth.tar", small["sc"]), SIZE)
    pair = torch.rand(1, 6, *SIZE, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        want, _ = ref.step(pair, None)
    parallel = {"state_dict": {f"module.{k}": v for k, v in small["sc"].items()}}  # saved from DataParallel
    for name, obj in (("bare", small["sc"]), ("dp", parallel)):
        torch.save(obj, tmp_path / name)
        model, card = load_sc_sfmlearner(tmp_path / name, SIZE)
        with torch.no_grad():
            got, _ = model.step(pair, None)
        torch.testing.assert_close(got, want, atol=0, rtol=0)
    assert card.provenance["stripped_prefix"] == "module."


# -- every attribution method and the trust checks ---------------------------------------------------------
@pytest.mark.parametrize("family", ["md2", "sc"])
def test_every_attribution_method_runs(files, family, kitti_mini):
    """Each method the families can take (all but AVO's attention and the segment ablation, which
    needs masks this data lacks) gives maps of both frames."""
    from avo_xai.attribution import AttributionSettings, SequenceExplainer
    from avo_xai.attribution.methods import METHODS
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.inference.frames import FrameStack

    model, card = _load(_spec(family, files[family][0], TINY))
    stack = FrameStack.load(KittiOdometry(kitti_mini).sequence("06"), range(5), model.input_size, progress=False)
    for method in sorted(set(METHODS) - {"attention", "feature_ablation"}):
        settings = AttributionSettings(steps=4, warn_above=float("inf"))
        result = SequenceExplainer(model, card, settings, method=method).explain(stack, range(4, 5), progress=False)
        (frame,) = result.frames
        assert frame.cur.shape == (3, *model.input_size) and np.isfinite(frame.cur).all(), method
        assert np.abs(frame.cur).sum() > 0 and np.abs(frame.prev).sum() > 0, method


def test_trust_checks_run_and_find_no_memory(files, kitti_mini, tmp_path, capsys):
    out = tmp_path / "trust"
    spec = _spec("sc", files["sc"][0], TINY)
    assert _run("trust", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models", spec,
                "--methods", "saliency", "--steps", "8", "--sanity-frames", "1", "--sanity-steps", "4",
                "--patch", "4", "--curve-steps", "2", "--n-random", "1", "--no-cache", "--out", out) == 0, \
        capsys.readouterr().err
    memory = pd.read_csv(out / "memory.csv")
    assert (memory["memory_share"] == 0).all() and (memory["memory_sum"] == 0).all()  # stateless: no memory rows
    stages = list(pd.read_csv(out / "sanity.csv")["stage"].drop_duplicates())
    assert stages == ["pose.2", "pose.1", "pose.0", "squeeze", "layer4", "layer3", "layer2", "layer1", "conv1"]
    assert (out / "trust.csv").is_file() and (out / "report.html").is_file()
