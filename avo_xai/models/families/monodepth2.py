"""monodepth2's pose network (``--models monodepth2:DIR[:HxW]``).

DIR is a folder monodepth2's trainer writes (``models/weights_N``) with ``pose_model_type``
``separate_resnet`` (its default): ``pose_encoder.pth`` and ``pose.pth``, each the plain
``state_dict()`` of one module (``trainer.py`` save_model; it adds ``height``, ``width`` and
``use_stereo`` only to the depth ``encoder.pth``, and such entries are ignored here too).

Its conventions, which this module reproduces:

- ``networks/resnet_encoder.py``: ``ResnetEncoder(num_layers, pretrained, num_input_images=2)``,
  a torchvision ResNet (18 or 50; any depth is read from the keys) under ``encoder.`` whose conv1
  takes 6 channels, the two frames stacked as [frame t-1, frame t] (``trainer.py`` predict_poses
  for frame id -1); it normalises its own input: RGB in [0, 1] -> (x - 0.45) / 0.225. Its
  features are [relu(bn1(conv1(x))), layer1(maxpool(.)), layer2, layer3, layer4];
- ``networks/pose_decoder.py``: ``PoseDecoder(num_ch_enc, num_input_features=1,
  num_frames_to_predict_for=2)`` (the trainer's values) on the last feature: relu(squeeze 1x1 to
  256) -> 3x3 conv -> relu -> 3x3 conv -> relu -> 1x1 conv to 6 per frame, the mean over H and W,
  times 0.01, viewed (-1, frames, 1, 6): axis-angle first, then translation. The trainer reads
  frame index 0 only (``axisangle[:, 0]``), and so does this adapter; how many frames the file
  predicts is read from ``net.3``'s shape;
- ``layers.py`` transformation_from_parameters(axisangle, translation, invert=False): M =
  T(translation) @ R(axisangle), R by Rodrigues (monodepth2 adds 1e-7 to the angle when it takes
  the axis; the exact exponential here differs from it by far less than float32 resolves). M maps
  points of camera t-1 into camera t (the trainer inverts it for frame -1 to warp t-1 into t), so
  the motion from t-1 to t, the pose of camera t in camera t-1 (avo-xai's inv(P_{t-1}) P_t), is
  M^-1. ``evaluate_pose.py`` compares M with the inverse of the ground truth's relative pose, the
  same statement.

monodepth2 composes no full trajectory itself (``evaluate_pose.py`` scores 5-frame snippets);
:meth:`Monodepth2Pose.trajectory` composes the motions as the pose scripts of that family do,
P_k = P_{k-1} @ M_k^-1 from the start pose (SC-SfMLearner's ``test_vo.py``; see there).
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path

import numpy as np
import torch
from torch import nn

from avo_xai.errors import CheckpointError
from avo_xai.geometry.se3 import se3_inverse, se3_log, so3_exp
from avo_xai.models._resnet import (
    PoseDecoder,
    ResnetEncoder,
    build_empty,
    layout_from_keys,
    load_strict,
    pose_stages,
    read_weights,
    tensor_entries,
)
from avo_xai.models.contract import DAMAGED, check_batchnorm_statistics, check_input_size
from avo_xai.models.protocol import ContextSpec, ModelCard
from avo_xai.models.registry import file_family, parse_path_spec

SPEC_PREFIX = "monodepth2:"
DEFAULT_INPUT_SIZE: tuple[int, int] = (192, 640)  # options.py --height 192 --width 640
ENCODER_FILE = "pose_encoder.pth"
DECODER_FILE = "pose.pth"
#: non-tensor entries monodepth2's save_model adds to an encoder file (only the depth one)
IGNORED_ENTRIES = ("height", "width", "use_stereo")
INPUT_FRAMES = 2  # num_input_images of the pose encoder
FIX = (f"monodepth2:DIR takes the folder its trainer saves (models/weights_N with {ENCODER_FILE} and "
       f"{DECODER_FILE}, pose_model_type separate_resnet)")

CONVENTIONS = {
    "source": "github.com/nianticlabs/monodepth2",
    "files": {"encoder": "networks/resnet_encoder.py", "decoder": "networks/pose_decoder.py",
              "transform": "layers.py transformation_from_parameters", "inputs": "trainer.py predict_poses"},
    "input": "[frame t-1, frame t] stacked on channels, RGB in [0, 1]",
    "normalisation": "(x - 0.45) / 0.225 inside the encoder",
    "output_scale": 0.01,
    "order": "axis-angle (3), then translation (3); frame index 0 of num_frames_to_predict_for",
    "transform": "M = T(translation) @ R(axisangle) (Rodrigues) maps camera t-1 points to camera t",
    "motion": "M^-1, the pose of camera t in camera t-1",
    "trajectory": "P_k = P_{k-1} @ M_k^-1 from the start pose",
    "default_input_size": list(DEFAULT_INPUT_SIZE),
}


# -- the pose convention --------------------------------------------------------------------------
def transformation_from_parameters(axisangle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """monodepth2's M (invert=False) = T(translation) @ R(axisangle), (..., 3) each -> (..., 4, 4).
    Differentiable."""
    top = torch.cat([so3_exp(axisangle), translation.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def motion_from_native(native: torch.Tensor) -> torch.Tensor:
    """The motion t-1 -> t (..., 4, 4) from a native output (..., 6) = (axisangle, translation):
    M^-1."""
    return se3_inverse(transformation_from_parameters(native[..., :3], native[..., 3:6]))


# -- the protocol adapter ----------------------------------------------------------------------------
class Monodepth2Pose(nn.Module):
    """monodepth2's pose encoder and decoder behind avo-xai's model protocol.

    - ``preprocess``: none (RGB in [0, 1]: the encoder normalises its own input);
    - no state (``context`` none): every pair is estimated on its own;
    - ``step`` -> native (B, 6): the decoder's frame-0 output, axis-angle then translation;
    - ``to_xi`` -> the se(3) motion from t-1 to t, log(M^-1) (translation first).

    Inference only: ``train()`` leaves it in eval mode (BatchNorm's running statistics).
    """

    context = ContextSpec("none")

    def __init__(self, encoder: ResnetEncoder, decoder: PoseDecoder,
                 input_size: tuple[int, int] = DEFAULT_INPUT_SIZE) -> None:
        super().__init__()
        self.pose_encoder = encoder
        self.pose_decoder = decoder
        self.input_size = (int(input_size[0]), int(input_size[1]))
        super().train(False)

    def train(self, mode: bool = True) -> Monodepth2Pose:
        # an explanation adapter: BatchNorm batch statistics would change the function
        return super().train(False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The layout's own call: (B, 6, H, W) RGB pairs in [0, 1] -> (axisangle, translation),
        each (B, frames, 1, 3), as the repository's decoder returns them."""
        out = self.pose_decoder(self.pose_encoder(x)[-1]).unsqueeze(2)
        return out[..., :3], out[..., 3:]

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1] as it is: monodepth2's encoder applies (x - 0.45) / 0.225 itself."""
        return images

    def initial_state(self, batch: int, like: torch.Tensor) -> None:
        return None

    def step(self, pair: torch.Tensor, state=None) -> tuple[torch.Tensor, None]:
        """(B, 6, H, W) pair [t-1, t] -> native (B, 6) = (axisangle, translation) of frame 0."""
        return self.pose_decoder(self.pose_encoder(pair)[-1])[:, 0], None

    def to_xi(self, native: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """xi (B, 6) of the motion t-1 -> t: log(M^-1), M = T(translation) R(axisangle).
        ``reference`` is not used (each pair stands alone). Differentiable."""
        if native.shape[-1] != 6:
            raise ValueError(f"a monodepth2 native output has 6 columns (axisangle, translation), "
                             f"got shape {tuple(native.shape)}")
        return se3_log(motion_from_native(native))

    def trajectory(self, xi: np.ndarray, natives: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Absolute poses (N, 4, 4), float64: P_0 = ``start``, P_k = P_{k-1} @ M_k^-1, M_k the
        transformation_from_parameters of step k's native (axisangle, translation), composed as
        SC-SfMLearner's test_vo.py composes its pose_vec2mat (monodepth2 ships no trajectory
        script; its evaluate_pose.py agrees that M_k^-1 is the step's motion). ``xi`` is not read."""
        natives = np.asarray(natives, dtype=np.float64)
        if natives.ndim != 2 or natives.shape[1] != 6:
            raise ValueError(f"natives must be (N-1, 6), got shape {natives.shape}")
        motions = motion_from_native(torch.from_numpy(natives)).numpy()
        poses = [np.eye(4) if start is None else np.asarray(start, dtype=np.float64)]
        for motion in motions:
            poses.append(poses[-1] @ motion)
        return np.stack(poses)

    def randomisation_stages(self) -> list[tuple[str, list[nn.Module]]]:
        """The sanity cascade: the decoder's convs from the output, then layer4 .. conv1."""
        return pose_stages(self.pose_encoder, self.pose_decoder)


# -- loading -----------------------------------------------------------------------------------------
def parse_monodepth2_spec(spec: str) -> tuple[Path, tuple[int, int]]:
    """``monodepth2:DIR[:HxW]`` -> (folder, (H, W)); the size defaults to 192x640 (options.py)."""
    return parse_path_spec(spec, SPEC_PREFIX, DEFAULT_INPUT_SIZE, "DIR")


def _other_family(state: dict) -> str | None:
    """What a state_dict of another layout is, for the message."""
    keys = [str(k) for k in state]
    if any(k.startswith(("encoder.encoder.", "decoder.net.")) for k in keys):
        return "an SC-SfMLearner PoseResNet checkpoint: load it with sc-sfmlearner:FILE"
    return None


def _read(path: Path, what: str) -> dict:
    obj = read_weights(path, f"monodepth2 {what}", FIX)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} holds a {type(obj).__name__}, not the state_dict of monodepth2's {what}; {FIX}")
    inner = obj.get("state_dict")
    other = _other_family(inner if isinstance(inner, dict) else obj)
    if other:
        raise CheckpointError(f"{path} is {other}, not monodepth2's {what}")
    return tensor_entries(obj, path, f"monodepth2 {what}", FIX, ignore=IGNORED_ENTRIES)


def load_monodepth2(folder, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE) -> tuple[Monodepth2Pose, ModelCard]:
    """Load monodepth2's pose_encoder.pth and pose.pth from ``folder`` for frames of
    ``input_size`` (H, W): keys and shapes must match the layout exactly (the ResNet's depth is
    read from the encoder's keys, the predicted frames from net.3's shape)."""
    from avo_xai._fs import sha256_of

    folder = Path(folder).expanduser()
    size = check_input_size(input_size, f"monodepth2 input size for {folder}")
    if folder.is_file():
        hint = ""
        with contextlib.suppress(Exception):  # only a hint: the message stands without it
            obj = torch.load(folder, map_location="cpu", weights_only=True)
            inner = obj.get("state_dict", obj) if isinstance(obj, dict) else {}
            other = _other_family(inner) if isinstance(inner, dict) else None
            hint = f"; it is {other}" if other else ""
        raise CheckpointError(f"monodepth2 model {folder} is a file, not a folder{hint}; {FIX}")
    if not folder.is_dir():
        raise CheckpointError(f"monodepth2 folder {folder} does not exist; {FIX}")
    enc_path, dec_path = folder / ENCODER_FILE, folder / DECODER_FILE
    enc_state = _read(enc_path, "pose encoder")
    layout = layout_from_keys(enc_state, "encoder.", enc_path, "monodepth2 pose encoder")
    if layout.in_channels != 3 * INPUT_FRAMES:
        depth = ", one frame: the depth encoder (encoder.pth), not the pose encoder" if layout.in_channels == 3 else ""
        raise CheckpointError(f"{enc_path}: encoder.conv1.weight takes {layout.in_channels} channels{depth}; "
                              f"monodepth2's pose encoder takes two frames (num_input_images=2, 6 channels); {FIX}")
    check_batchnorm_statistics(enc_state, str(enc_path), DAMAGED)
    encoder = build_empty(ResnetEncoder, layout, normalise=True)
    filled = load_strict(encoder, enc_state, enc_path, f"monodepth2 {layout.name} pose encoder", FIX)

    dec_state = _read(dec_path, "pose decoder")
    head = dec_state.get("net.3.weight")
    frames = int(head.shape[0]) // 6 if head is not None and head.dim() >= 1 and head.shape[0] % 6 == 0 else 1
    frames = max(frames, 1)
    check_batchnorm_statistics(dec_state, str(dec_path), DAMAGED)
    decoder = build_empty(PoseDecoder, layout.stage_channels[-1], frames)
    load_strict(decoder, dec_state, dec_path, f"monodepth2 pose decoder (on {layout.name}, 6 outputs for each of "
                f"{frames} frame{'s' if frames > 1 else ''})", FIX)
    model = Monodepth2Pose(encoder, decoder, size).eval()
    enc_sha, dec_sha = sha256_of(enc_path), sha256_of(dec_path)
    sha = hashlib.sha256(f"monodepth2 {ENCODER_FILE}={enc_sha} {DECODER_FILE}={dec_sha}".encode()).hexdigest()
    card = ModelCard(
        kind="monodepth2", arch=f"monodepth2-{layout.name}", path=folder, sha256=sha, input_size=size,
        target_cov=None,
        provenance=CONVENTIONS | {
            "folder": str(folder), "encoder_file": str(enc_path), "encoder_sha256": enc_sha,
            "decoder_file": str(dec_path), "decoder_sha256": dec_sha, "resnet": layout.name,
            "resnet_blocks": list(layout.blocks), "bottleneck": layout.bottleneck,
            "frames_predicted": decoder.frames, "frame_used": 0,
            "filled_num_batches_tracked": filled})
    return model, card


FAMILY = file_family(
    "monodepth2", SPEC_PREFIX, parse_monodepth2_spec, load_monodepth2,
    display=lambda spec, card: f"monodepth2:{Path(card.path).resolve().name}",
    help="monodepth2:DIR[:HxW], a monodepth2 weights folder (pose_encoder.pth, pose.pth; default 192x640)",
    conventions=CONVENTIONS)

