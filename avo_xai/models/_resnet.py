"""The pieces the ResNet pose families share: torchvision's ResNet layout, monodepth2's pose
encoder and decoder around it, and strict loading of their weight files.

Why a hand-written ResNet: torchvision cannot be used here. PyPI's torchvision fails to import
beside this project's CPU build of torch ("operator torchvision::nms does not exist"), and the
only torchvision that installs is a 5 GB CUDA build. So :class:`ResNet` reproduces
``torchvision.models.resnet.ResNet`` (BasicBlock / Bottleneck v1.5, stride in the 3x3 conv) with
the same module names and state_dict keys: ``conv1``, ``bn1``, ``relu``, ``maxpool``,
``layer1`` .. ``layer4`` of blocks ``N.conv1/bn1/conv2/bn2[/conv3/bn3]/downsample.0/1``,
``avgpool``, ``fc``; so a torchvision ResNet's state_dict loads into it as it is.

monodepth2 (networks/resnet_encoder.py, networks/pose_decoder.py) wraps such a ResNet as its
pose encoder (``ResnetEncoder``, the ResNet under ``encoder``, conv1 widened to 3 *
num_input_images channels) and puts a small convolutional decoder on its last feature map;
SC-SfMLearner-Release (models/resnet_encoder.py, models/PoseResNet.py) copies both, minus the
encoder's input normalisation. :class:`ResnetEncoder` and :class:`PoseDecoder` are those two
modules, with their keys. The family modules (:mod:`avo_xai.models.families`) add each
repository's conventions and files.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from avo_xai.errors import CheckpointError

#: ImageNet-ish mean and std of monodepth2's encoder (one value for every channel)
MONODEPTH2_MEAN = 0.45
MONODEPTH2_STD = 0.225
#: channels of torchvision's four stages before the block's expansion
STAGE_WIDTHS = (64, 128, 256, 512)
#: torchvision's named depths: blocks per stage and whether the blocks are bottlenecks
NAMED_DEPTHS: dict[int, tuple[tuple[int, int, int, int], bool]] = {
    18: ((2, 2, 2, 2), False), 34: ((3, 4, 6, 3), False), 50: ((3, 4, 6, 3), True),
    101: ((3, 4, 23, 3), True), 152: ((3, 8, 36, 3), True)}
#: bounds on what a file's keys and shapes may ask for before anything is built
MAX_BLOCKS = 256
MAX_CLASSES = 100_000
MAX_IN_CHANNELS = 3 * 64


# -- torchvision's ResNet --------------------------------------------------------------------------
def _conv3x3(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)


def _conv1x1(c_in: int, c_out: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions and the identity (or a 1x1 projection) added: ResNet-18/34."""

    expansion = 1

    def __init__(self, c_in: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = _conv3x3(c_in, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU()  # torchvision's is in place: the same function, kept out of place for attribution hooks
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        skip = x if self.downsample is None else self.downsample(x)
        return self.relu(out + skip)


class Bottleneck(nn.Module):
    """1x1 down, 3x3 (with the stride, torchvision's v1.5), 1x1 up to 4x: ResNet-50/101/152."""

    expansion = 4

    def __init__(self, c_in: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = _conv1x1(c_in, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU()
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        skip = x if self.downsample is None else self.downsample(x)
        return self.relu(out + skip)


@dataclass(frozen=True)
class ResNetLayout:
    """What tells torchvision's ResNets apart: blocks per stage, bottleneck or basic blocks, the
    channels conv1 takes and the classes of the (unused) fc layer."""

    blocks: tuple[int, int, int, int]
    bottleneck: bool
    in_channels: int = 3
    num_classes: int = 1000

    @property
    def depth(self) -> int:
        """The weighted layers: conv1, every block's convolutions, fc (18, 34, 50, ...)."""
        return 2 + (3 if self.bottleneck else 2) * sum(self.blocks)

    @property
    def name(self) -> str:
        return f"resnet{self.depth}"

    @property
    def stage_channels(self) -> tuple[int, int, int, int, int]:
        """Channels of the encoder's five feature maps (monodepth2's ``num_ch_enc``)."""
        exp = Bottleneck.expansion if self.bottleneck else BasicBlock.expansion
        return (64,) + tuple(w * exp for w in STAGE_WIDTHS)

    @classmethod
    def named(cls, depth: int, in_channels: int = 3, num_classes: int = 1000) -> ResNetLayout:
        """torchvision's resnet18 / 34 / 50 / 101 / 152."""
        if depth not in NAMED_DEPTHS:
            raise ValueError(f"torchvision has no ResNet-{depth}; choose {', '.join(map(str, NAMED_DEPTHS))}")
        blocks, bottleneck = NAMED_DEPTHS[depth]
        return cls(blocks, bottleneck, in_channels, num_classes)


class ResNet(nn.Module):
    """torchvision's ResNet, same module names and state_dict keys (see the module docstring)."""

    def __init__(self, layout: ResNetLayout) -> None:
        super().__init__()
        self.layout = layout
        block = Bottleneck if layout.bottleneck else BasicBlock
        self.conv1 = nn.Conv2d(layout.in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU()
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        c_in = 64
        for k, (planes, n) in enumerate(zip(STAGE_WIDTHS, layout.blocks, strict=True), start=1):
            stride = 1 if k == 1 else 2
            blocks = []
            for j in range(n):
                s = stride if j == 0 else 1
                down = None
                if j == 0 and (s != 1 or c_in != planes * block.expansion):
                    down = nn.Sequential(_conv1x1(c_in, planes * block.expansion, s),
                                         nn.BatchNorm2d(planes * block.expansion))
                blocks.append(block(c_in, planes, s, down))
                c_in = planes * block.expansion
            self.add_module(f"layer{k}", nn.Sequential(*blocks))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(c_in, layout.num_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """torchvision's classifier forward (the pose encoders use :meth:`features` instead)."""
        x = self.features(x)[-1]
        return self.fc(torch.flatten(self.avgpool(x), 1))

    def features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """monodepth2's five feature maps: relu(bn1(conv1(x))), then layer1(maxpool(that)),
        layer2, layer3, layer4."""
        feats = [self.relu(self.bn1(self.conv1(x)))]
        feats.append(self.layer1(self.maxpool(feats[-1])))
        for name in ("layer2", "layer3", "layer4"):
            feats.append(getattr(self, name)(feats[-1]))
        return feats


# -- monodepth2's pose network ----------------------------------------------------------------------
class ResnetEncoder(nn.Module):
    """monodepth2's ``ResnetEncoder`` (keys ``encoder.*``): a ResNet whose conv1 takes the frames
    stacked on channels. ``normalise``: monodepth2 maps its input (RGB in [0, 1]) to
    (x - 0.45) / 0.225 inside; SC-SfMLearner's copy does not (its data loader does)."""

    def __init__(self, layout: ResNetLayout, normalise: bool) -> None:
        super().__init__()
        self.encoder = ResNet(layout)
        self.normalise = bool(normalise)
        self.num_ch_enc = layout.stage_channels

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if self.normalise:
            x = (x - MONODEPTH2_MEAN) / MONODEPTH2_STD
        return self.encoder.features(x)


class PoseDecoder(nn.Module):
    """monodepth2's ``PoseDecoder`` for one input feature (keys ``net.0`` .. ``net.3``):
    relu(squeeze 1x1 to 256), two 3x3 convs of 256 with ReLU, a 1x1 conv to 6 numbers per
    predicted frame, the spatial mean, times 0.01. Returns (B, frames, 6) in the layout's own
    order (each family reads its six numbers its own way)."""

    def __init__(self, channels: int, frames: int = 1) -> None:
        super().__init__()
        self.frames = int(frames)
        self.net = nn.ModuleList([
            nn.Conv2d(channels, 256, 1),  # "squeeze"
            nn.Conv2d(256, 256, 3, 1, 1),  # ("pose", 0), num_input_features = 1
            nn.Conv2d(256, 256, 3, 1, 1),  # ("pose", 1)
            nn.Conv2d(256, 6 * self.frames, 1)])  # ("pose", 2)
        self.relu = nn.ReLU()

    def forward(self, last: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.net[0](last))
        out = self.relu(self.net[1](out))
        out = self.relu(self.net[2](out))
        out = self.net[3](out).mean(3).mean(2)
        return 0.01 * out.view(-1, self.frames, 6)


def pose_stages(encoder: ResnetEncoder, decoder: PoseDecoder, prefix: str = "") -> list[tuple[str, list[nn.Module]]]:
    """The sanity check's cascade, output to input: the decoder's convs from the last, then
    layer4 .. layer1 and conv1 with bn1 (fc and avgpool are not on the pose's path)."""
    res = encoder.encoder
    names = ("pose.2", "pose.1", "pose.0", "squeeze")
    stages = [(f"{prefix}{name}", [decoder.net[3 - k]]) for k, name in enumerate(names)]
    stages += [(f"{prefix}layer{k}", [getattr(res, f"layer{k}")]) for k in (4, 3, 2, 1)]
    return stages + [(f"{prefix}conv1", [res.conv1, res.bn1])]


# -- the layout a file holds ------------------------------------------------------------------------
def layout_from_keys(state: dict, prefix: str, path: Path, what: str) -> ResNetLayout:
    """The ResNet a state_dict's ``prefix``-keys describe: blocks per stage counted from
    ``layerK.J.`` keys, bottleneck where layer1.0 has conv3, conv1's input channels and fc's
    classes from their shapes. One-line error where the keys do not describe a ResNet."""
    pattern = re.compile(rf"{re.escape(prefix)}layer([1-4])\.(\d+)\.")
    seen: dict[int, set[int]] = {k: set() for k in (1, 2, 3, 4)}
    for key in state:
        m = pattern.match(key)
        if m:
            seen[int(m.group(1))].add(int(m.group(2)))
    blocks = []
    for k in (1, 2, 3, 4):
        if not seen[k]:
            raise CheckpointError(f"{path}: no {prefix}layer{k}.* weights, so it is not a {what} (a ResNet under "
                                  f"{prefix!r}); pass the file that repository saves")
        n = max(seen[k]) + 1
        if n > MAX_BLOCKS:
            raise CheckpointError(f"{path}: {prefix}layer{k} claims {n} blocks, more than any ResNet "
                                  f"({MAX_BLOCKS}); the file is damaged or not a {what}")
        gap = min(set(range(n)) - seen[k], default=None)
        if gap is not None:
            raise CheckpointError(f"{path}: missing {prefix}layer{k}.{gap}.conv1.weight (the keys skip block {gap} "
                                  f"of layer{k}); the file is damaged or not a {what}")
        blocks.append(n)
    bottleneck = f"{prefix}layer1.0.conv3.weight" in state
    conv1 = state.get(f"{prefix}conv1.weight")
    in_channels = int(conv1.shape[1]) if isinstance(conv1, torch.Tensor) and conv1.dim() == 4 else 6
    if not 1 <= in_channels <= MAX_IN_CHANNELS:
        raise CheckpointError(f"{path}: {prefix}conv1.weight takes {in_channels} channels; the file is damaged or "
                              f"not a {what}")
    fc = state.get(f"{prefix}fc.weight")
    classes = int(fc.shape[0]) if isinstance(fc, torch.Tensor) and fc.dim() == 2 else 1000
    if not 1 <= classes <= MAX_CLASSES:
        raise CheckpointError(f"{path}: {prefix}fc.weight has {classes} outputs, outside any ResNet "
                              f"(1..{MAX_CLASSES}); the file is damaged or not a {what}")
    return ResNetLayout(tuple(blocks), bottleneck, in_channels, classes)


# -- strict loading -------------------------------------------------------------------------------
def first_keys(keys: Iterable[str], n: int = 3) -> str:
    """The first ``n`` of ``keys`` (sorted) and how many more."""
    keys = sorted(keys)
    more = f" and {len(keys) - n} more" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


def read_weights(path: Path, what: str, fix: str) -> object:
    """What ``torch.load(path, weights_only=True)`` gives: plain containers of tensors and
    numbers only (a pickled module or any other object is refused). One-line errors."""
    if not path.is_file():
        raise CheckpointError(f"{what} {path} does not exist; {fix}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # weights_only refuses pickled modules; a corrupt file raises anything
        raise CheckpointError(f"{path} is not a plain PyTorch weights file ({type(err).__name__}: weights_only "
                              f"loading refuses it); {fix}") from None


def tensor_entries(state: dict, path: Path, what: str, fix: str, ignore: tuple[str, ...] = ()) -> dict:
    """``state`` as {key: tensor}, ``ignore``'d non-tensor entries left out; any other entry that
    is not a tensor, or a tensor that claims more values than its storage holds (an expanded,
    stride-0 tensor), is an error naming the key."""
    out = {}
    for key, value in state.items():
        if not isinstance(key, str):
            raise CheckpointError(f"{path}: a state_dict key {key!r} is not a string; not a {what}; {fix}")
        if isinstance(value, torch.Tensor):
            if value.numel() and value.untyped_storage().nbytes() < value.numel() * value.element_size():
                raise CheckpointError(f"{path}: {key} claims more values than the file stores (an expanded "
                                      f"tensor); not a saved {what}; {fix}")
            out[key] = value
        elif key not in ignore:
            raise CheckpointError(f"{path}: {key} is not a tensor (of type {type(value).__name__}); not a plain "
                                  f"{what} state_dict; {fix}")
    return out


def load_strict(module: nn.Module, state: dict, path: Path, what: str, fix: str) -> bool:
    """Load ``state`` into ``module`` with every key and shape matching and finite weights, else
    a one-line error naming the file, the key and ``fix``. BatchNorm's ``num_batches_tracked``
    may be absent (files of PyTorch 0.4.0; eval mode never reads it): returns whether it was."""
    own = module.state_dict()
    filled = sorted(k for k in set(own) - set(state) if k.endswith(".num_batches_tracked"))
    missing = set(own) - set(state) - set(filled)
    unexpected = set(state) - set(own)
    if missing or unexpected:
        parts = ([f"missing {first_keys(missing)}"] if missing else []) + \
                ([f"unexpected {first_keys(unexpected)}"] if unexpected else [])
        raise CheckpointError(f"{path} does not fit the {what} layout: {'; '.join(parts)}; {fix}")
    for key, ref in own.items():
        if key in filled:
            continue
        value = state[key]
        if tuple(value.shape) != tuple(ref.shape):
            raise CheckpointError(f"{path}: {key} has shape {tuple(value.shape)} where the {what} layout needs "
                                  f"{tuple(ref.shape)}; the file is damaged or of another architecture; {fix}")
        if ref.is_floating_point() and not value.is_floating_point():
            raise CheckpointError(f"{path}: {key} holds {str(value.dtype).removeprefix('torch.')} values, not "
                                  f"weights; the file is damaged; {fix}")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise CheckpointError(f"{path}: {key} holds NaN or infinite weights; use a checkpoint saved before "
                                  "training diverged")
    full = {k: (state[k].to(own[k].dtype) if k not in filled else torch.zeros((), dtype=torch.long)) for k in own}
    # assign: a module built on the meta device (no initialisation to throw away) takes the values
    module.load_state_dict(full, strict=True, assign=True)
    return bool(filled)


def build_empty(factory, *args, **kwargs) -> nn.Module:
    """``factory(*args, **kwargs)`` on the meta device: shapes without initialised weights, for
    :func:`load_strict` to fill (a ResNet-50's random initialisation costs more than its loading)."""
    with torch.device("meta"):
        return factory(*args, **kwargs)
