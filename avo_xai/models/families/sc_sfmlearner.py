"""SC-SfMLearner's pose network (``--models sc-sfmlearner:FILE[:HxW]``).

FILE is the pose checkpoint SC-SfMLearner-Release's ``train.py`` saves (``exp_pose_model_best.pth.tar``,
``exp_pose_checkpoint.pth.tar``): a dict with ``state_dict`` (``pose_net.module.state_dict()``)
beside entries such as ``epoch``, which are not read; a bare state_dict loads too.

Its conventions, which this module reproduces:

- ``models/PoseResNet.py``: ``PoseResNet(num_layers=18)`` = ``ResnetEncoder(num_layers,
  num_input_images=2)`` under ``encoder`` (``models/resnet_encoder.py``, monodepth2's encoder: a
  torchvision ResNet under ``encoder.encoder.``, conv1 on 6 channels; any depth is read from
  the keys) and ``PoseDecoder(num_ch_enc)`` under ``decoder`` (monodepth2's decoder with
  num_frames_to_predict_for=1: ``decoder.net.3`` has 6 outputs). ``forward(img1, img2)`` stacks
  [img1, img2] = [frame t-1, frame t] on channels (``scripts/test_vo.py``);
- its encoder does not normalise: the inputs are normalised outside the network, (x - 0.45) /
  0.225 of RGB in [0, 1] (``custom_transforms.Normalize`` in train.py, the same in test_vo.py),
  so here that is the model's ``preprocess``;
- the decoder's output is the mean over H and W, times 0.01, a 6-vector: translation first,
  then Euler angles (x, y, z);
- ``inverse_warp.py`` pose_vec2mat(vec, 'euler') = [R | t] with euler2mat's R = Rx @ Ry @ Rz
  (right-handed: Rx = [[1,0,0],[0,c,-s],[0,s,c]], Ry = [[c,0,s],[0,1,0],[-s,0,c]], Rz =
  [[c,-s,0],[s,c,0],[0,0,1]]);
- ``scripts/test_vo.py`` integrates global_pose = global_pose @ inv(pose_mat) from the identity,
  so the motion from t-1 to t (the pose of camera t in camera t-1, avo-xai's inv(P_{t-1}) P_t)
  is inv([R | t]). :meth:`SCSfMLearnerPose.trajectory` composes the same way from the start pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from avo_xai.errors import CheckpointError
from avo_xai.geometry.se3 import se3_inverse, se3_log
from avo_xai.models._resnet import (
    MONODEPTH2_MEAN,
    MONODEPTH2_STD,
    PoseDecoder,
    ResnetEncoder,
    ResNetLayout,
    build_empty,
    layout_from_keys,
    load_strict,
    pose_stages,
    read_weights,
    tensor_entries,
)
from avo_xai.models.contract import DAMAGED, check_batchnorm_statistics, check_input_size
from avo_xai.models.protocol import ContextSpec, ModelCard
from avo_xai.models.registry import file_family, parse_path_spec, stem_name

SPEC_PREFIX = "sc-sfmlearner:"
DEFAULT_INPUT_SIZE: tuple[int, int] = (256, 832)  # train.py / test_vo.py --img-height 256 --img-width 832
INPUT_FRAMES = 2
FIX = ("sc-sfmlearner:FILE takes the pose checkpoint SC-SfMLearner-Release's train.py saves "
       "(exp_pose_model_best.pth.tar: a dict with state_dict)")

CONVENTIONS = {
    "source": "github.com/JiawangBian/SC-SfMLearner-Release",
    "files": {"network": "models/PoseResNet.py, models/resnet_encoder.py",
              "transform": "inverse_warp.py pose_vec2mat / euler2mat", "trajectory": "scripts/test_vo.py"},
    "input": "[frame t-1, frame t] stacked on channels",
    "normalisation": "(x - 0.45) / 0.225 of RGB in [0, 1], outside the network (preprocess)",
    "output_scale": 0.01,
    "order": "translation (3), then Euler angles x, y, z (3)",
    "transform": "pose_vec2mat = [R | t], R = Rx @ Ry @ Rz",
    "motion": "inv([R | t]), the pose of camera t in camera t-1",
    "trajectory": "P_k = P_{k-1} @ inv(pose_mat_k) from the start pose (test_vo.py)",
    "default_input_size": list(DEFAULT_INPUT_SIZE),
}


# -- the pose convention --------------------------------------------------------------------------
def euler2mat(angles: torch.Tensor) -> torch.Tensor:
    """inverse_warp.py's euler2mat: angles (..., 3) = (x, y, z) -> Rx @ Ry @ Rz (..., 3, 3).
    Differentiable."""
    c, s = torch.cos(angles), torch.sin(angles)
    one, zero = torch.ones_like(c[..., 0]), torch.zeros_like(c[..., 0])

    def mat(rows):
        return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)

    rx = mat([[one, zero, zero], [zero, c[..., 0], -s[..., 0]], [zero, s[..., 0], c[..., 0]]])
    ry = mat([[c[..., 1], zero, s[..., 1]], [zero, one, zero], [-s[..., 1], zero, c[..., 1]]])
    rz = mat([[c[..., 2], -s[..., 2], zero], [s[..., 2], c[..., 2], zero], [zero, zero, one]])
    return rx @ ry @ rz


def pose_vec2mat(vec: torch.Tensor) -> torch.Tensor:
    """inverse_warp.py's pose_vec2mat (euler): (..., 6) = (t, angles) -> [R | t] as (..., 4, 4)."""
    top = torch.cat([euler2mat(vec[..., 3:6]), vec[..., :3, None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def motion_from_native(native: torch.Tensor) -> torch.Tensor:
    """The motion t-1 -> t (..., 4, 4) from a native output (..., 6): inv(pose_vec2mat)."""
    return se3_inverse(pose_vec2mat(native))


# -- the layout ---------------------------------------------------------------------------------------
class PoseResNet(nn.Module):
    """models/PoseResNet.py's network, same keys (``encoder.encoder.*``, ``decoder.net.*``)."""

    def __init__(self, layout: ResNetLayout) -> None:
        super().__init__()
        self.encoder = ResnetEncoder(layout, normalise=False)
        self.decoder = PoseDecoder(layout.stage_channels[-1], frames=1)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
        """The repository's call: normalised frames t-1 and t, (B, 3, H, W) each -> pose (B, 6)."""
        return self.decoder(self.encoder(torch.cat([img1, img2], dim=1))[-1]).view(-1, 6)


# -- the protocol adapter ----------------------------------------------------------------------------
class SCSfMLearnerPose(nn.Module):
    """SC-SfMLearner's PoseResNet behind avo-xai's model protocol.

    - ``preprocess``: (x - 0.45) / 0.225 (its data transforms; the network does not normalise);
    - no state (``context`` none);
    - ``step`` -> native (B, 6): the network's output, translation then Euler angles (x, y, z);
    - ``to_xi`` -> the se(3) motion from t-1 to t, log(inv(pose_vec2mat(native))).

    Inference only: ``train()`` leaves it in eval mode.
    """

    context = ContextSpec("none")

    def __init__(self, net: PoseResNet, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE) -> None:
        super().__init__()
        self.net = net
        self.input_size = (int(input_size[0]), int(input_size[1]))
        super().train(False)

    def train(self, mode: bool = True) -> SCSfMLearnerPose:
        # an explanation adapter: BatchNorm batch statistics would change the function
        return super().train(False)

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
        """The layout's own call (see :meth:`PoseResNet.forward`)."""
        return self.net(img1, img2)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1], (N, 3, H, W) -> (x - 0.45) / 0.225, as SC-SfMLearner's Normalize."""
        return (images - MONODEPTH2_MEAN) / MONODEPTH2_STD

    def initial_state(self, batch: int, like: torch.Tensor) -> None:
        return None

    def step(self, pair: torch.Tensor, state=None) -> tuple[torch.Tensor, None]:
        """(B, 6, H, W) preprocessed pair [t-1, t] -> native (B, 6) = (translation, Euler x y z)."""
        return self.net.decoder(self.net.encoder(pair)[-1])[:, 0], None

    def to_xi(self, native: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """xi (B, 6) of the motion t-1 -> t: log(inv([Rx Ry Rz | t])). ``reference`` is not
        used (each pair stands alone). Differentiable."""
        if native.shape[-1] != 6:
            raise ValueError(f"an SC-SfMLearner native output has 6 columns (translation, Euler angles), "
                             f"got shape {tuple(native.shape)}")
        return se3_log(motion_from_native(native))

    def trajectory(self, xi: np.ndarray, natives: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Absolute poses (N, 4, 4), float64, as scripts/test_vo.py composes them: P_0 =
        ``start`` (test_vo.py's identity), P_k = P_{k-1} @ inv(pose_vec2mat(native_k)). ``xi``
        is not read."""
        natives = np.asarray(natives, dtype=np.float64)
        if natives.ndim != 2 or natives.shape[1] != 6:
            raise ValueError(f"natives must be (N-1, 6), got shape {natives.shape}")
        mats = pose_vec2mat(torch.from_numpy(natives)).numpy()
        poses = [np.eye(4) if start is None else np.asarray(start, dtype=np.float64)]
        for mat in mats:
            poses.append(poses[-1] @ np.linalg.inv(mat))
        return np.stack(poses)

    def randomisation_stages(self) -> list[tuple[str, list[nn.Module]]]:
        """The sanity cascade: the decoder's convs from the output, then layer4 .. conv1."""
        return pose_stages(self.net.encoder, self.net.decoder)


# -- loading -----------------------------------------------------------------------------------------
def parse_sc_sfmlearner_spec(spec: str) -> tuple[Path, tuple[int, int]]:
    """``sc-sfmlearner:FILE[:HxW]`` -> (file, (H, W)); the size defaults to 256x832."""
    return parse_path_spec(spec, SPEC_PREFIX, DEFAULT_INPUT_SIZE, "FILE")


def _monodepth2_file(state: dict) -> str | None:
    """Which monodepth2 file a state_dict is, for the message."""
    keys = [str(k) for k in state]
    if keys and all(k.startswith("net.") for k in keys):
        return "monodepth2's pose decoder (pose.pth)"
    if any(k.startswith("encoder.") for k in keys) and not any(k.startswith("encoder.encoder.") for k in keys):
        return "a monodepth2 encoder file (pose_encoder.pth, keys encoder.*)"
    return None


def load_sc_sfmlearner(path, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE) -> tuple[SCSfMLearnerPose, ModelCard]:
    """Load an SC-SfMLearner pose checkpoint for frames of ``input_size`` (H, W): every key and
    shape must match PoseResNet (depth read from the keys; a DataParallel ``module.`` prefix is
    removed)."""
    from avo_xai._fs import sha256_of

    path = Path(path).expanduser()
    size = check_input_size(input_size, f"SC-SfMLearner input size for {path}")
    if path.is_dir():
        md2 = " (it holds pose_encoder.pth: a monodepth2 folder, load it with monodepth2:DIR)" if (
            path / "pose_encoder.pth").is_file() else ""
        raise CheckpointError(f"SC-SfMLearner checkpoint {path} is a folder{md2}; {FIX}")
    obj = read_weights(path, "SC-SfMLearner checkpoint", FIX)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} holds a {type(obj).__name__}, not an SC-SfMLearner checkpoint; {FIX}")
    if "param_groups" in obj and "state" in obj:
        raise CheckpointError(f"{path} is an optimizer state, not the pose network; {FIX}")
    container = "state_dict" if isinstance(obj.get("state_dict"), dict) else ""
    state = obj["state_dict"] if container else obj
    prefix = "module." if state and all(str(k).startswith("module.") for k in state) else ""
    state = {(k[len(prefix):] if isinstance(k, str) else k): v for k, v in state.items()}
    md2 = _monodepth2_file(state)
    if md2:
        raise CheckpointError(f"{path} is {md2}, not an SC-SfMLearner pose checkpoint; load the folder that holds "
                              "pose_encoder.pth and pose.pth with monodepth2:DIR")
    state = tensor_entries(state, path, "SC-SfMLearner pose network", FIX)
    layout = layout_from_keys(state, "encoder.encoder.", path, "SC-SfMLearner PoseResNet")
    if layout.in_channels != 3 * INPUT_FRAMES:
        depth = ", one frame: the depth network (dispnet), not the pose network" if layout.in_channels == 3 else ""
        raise CheckpointError(f"{path}: encoder.encoder.conv1.weight takes {layout.in_channels} channels{depth}; "
                              "SC-SfMLearner's PoseResNet takes two frames (6 channels); pass its exp_pose file")
    check_batchnorm_statistics(state, str(path), DAMAGED)
    net = build_empty(PoseResNet, layout)
    filled = load_strict(net, state, path, f"SC-SfMLearner PoseResNet ({layout.name})", FIX)
    model = SCSfMLearnerPose(net, size).eval()
    card = ModelCard(
        kind="sc-sfmlearner", arch=f"sc-sfmlearner-{layout.name}", path=path, sha256=sha256_of(path),
        input_size=size, target_cov=None,
        provenance=CONVENTIONS | {
            "file": str(path), "container": container or "bare state_dict", "stripped_prefix": prefix or None,
            "epoch": obj.get("epoch") if container and isinstance(obj.get("epoch"), (int, float)) else None,
            "resnet": layout.name, "resnet_blocks": list(layout.blocks), "bottleneck": layout.bottleneck,
            "frames_predicted": 1, "filled_num_batches_tracked": filled})
    return model, card


FAMILY = file_family(
    "sc-sfmlearner", SPEC_PREFIX, parse_sc_sfmlearner_spec, load_sc_sfmlearner,
    display=lambda spec, card: stem_name("sc-sfmlearner", card.path),
    help="sc-sfmlearner:FILE[:HxW], an SC-SfMLearner-Release pose checkpoint (default 256x832)",
    conventions=CONVENTIONS)
