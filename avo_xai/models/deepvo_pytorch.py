"""Checkpoints of ChiWeiHsiao/DeepVO-pytorch (``--models deepvo-pytorch:PATH[:HxW]``).

That repository's DeepVO (``model.py``) is a FlowNetS-like encoder, conv1 .. conv6 with no
conv6_1, each block Conv2d(bias=False) -> BatchNorm2d -> LeakyReLU(0.1) -> Dropout; conv6's
output is flattened (not pooled), so the width of the first LSTM layer fixes the input size
(``params.py``: 184x608); a 2-layer LSTM of ``rnn_hidden_size`` (1000) units, batch first, a
dropout and a linear head to 6 numbers. ``main.py`` saves ``model.state_dict()`` as it is.

Its pose convention (``data_helper.py``, ``helper.py``), which this module reproduces:

- a 6-vector is Euler angles, then translation. The angles come from ``euler_from_matrix``:
  intrinsic y-x-z, R = Ry(a0) Rx(a1) Rz(a2), so a0 is the rotation about the camera's y axis
  (KITTI's yaw, y points down), a1 about x, a2 about z;
- the label of step t of a window that starts at frame w is the difference to frame t-1:
  angles theta_t - theta_{t-1} (Euler angles subtracted; the a0 difference wrapped to
  [-pi, pi]) and translation R_w^T (p_t - p_{t-1}), the displacement in the axes of the
  window's FIRST frame. Summed over the window's steps they give frame t relative to frame w.

The adapter's native output per step is therefore 12 numbers: the network's 6 (``raw``), then
their running sum over the window (``cum``: frame t relative to the window's first frame); the
sum is carried in the state. ``to_xi`` turns two consecutive sums into the motion from t-1 to t.

``test.py`` predicts windows of 6 frames (overlap 5) from a zero state and sums their outputs
into a trajectory; :meth:`DeepVOPytorch.trajectory` composes them the same way, so that an
evaluation can write the trajectory test.py would (rather than the integral of xi).
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from avo_xai.errors import CheckpointError
from avo_xai.geometry.se3 import se3_inverse, se3_log
from avo_xai.models.contract import DAMAGED, check_batchnorm_statistics, check_input_size
from avo_xai.models.protocol import ContextSpec, ModelCard
from avo_xai.models.registry import file_family, parse_path_spec, stem_name

#: The encoder blocks of DeepVO-pytorch's model.py: name, kernel, stride (padding (k-1)//2).
LAYERS: tuple[tuple[str, int, int], ...] = (
    ("conv1", 7, 2), ("conv2", 5, 2), ("conv3", 5, 2), ("conv3_1", 3, 1), ("conv4", 3, 2),
    ("conv4_1", 3, 1), ("conv5", 3, 2), ("conv5_1", 3, 1), ("conv6", 3, 2))
#: Output channels of those blocks in model.py (a checkpoint's own are read from its weights).
WIDTHS: tuple[int, ...] = (64, 128, 256, 256, 512, 512, 512, 512, 1024)
HIDDEN = 1000  # params.py rnn_hidden_size
LSTM_LAYERS = 2
CONV_DROPOUT: tuple[float, ...] = (0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, 0.5)  # params.py
RNN_DROPOUT_OUT = 0.5  # params.py rnn_dropout_out (rnn_dropout_between is 0)

DEFAULT_INPUT_SIZE: tuple[int, int] = (184, 608)  # params.py img_h, img_w
WINDOW = 6  # test.py: seq_len = (5 + 7) // 2, overlap seq_len - 1
#: params.py: frames in [0, 1] minus 0.5, then normalised by these (computed after the 0.5).
IMG_MEANS: tuple[float, float, float] = (0.19007764876619865, 0.15170388157131237, 0.10659445665650864)
IMG_STDS: tuple[float, float, float] = (0.2610784009469139, 0.25729316928935814, 0.25163823815039915)
#: Sizes the repository and its forks train at, for naming the size of a file that does not fit.
COMMON_SIZES: tuple[tuple[int, int], ...] = (
    (184, 608), (192, 640), (96, 320), (128, 416), (256, 832), (376, 1241), (384, 1280), (480, 640))
SPEC_PREFIX = "deepvo-pytorch:"


# -- the layout ------------------------------------------------------------------------------------
def encoder_grid(input_size: tuple[int, int]) -> tuple[int, int]:
    """Spatial size (h, w) of conv6's output for an input (H, W): ceil(H/64), ceil(W/64)."""
    h, w = (int(v) for v in input_size)
    for _, k, s in LAYERS:
        p = (k - 1) // 2
        h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
    return h, w


def _block(c_in: int, c_out: int, kernel: int, stride: int, dropout: float) -> nn.Sequential:
    # indices 0 (conv) and 1 (batch norm) are the state_dict keys convN.0.*, convN.1.*
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride=stride, padding=(kernel - 1) // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.LeakyReLU(0.1),
        nn.Dropout(dropout))


class DeepVOPytorchNet(nn.Module):
    """DeepVO-pytorch's network, same modules and state_dict keys, for one input size (H, W).

    ``widths`` (the 9 conv blocks' channels) and ``hidden`` default to the repository's; the
    loader reads a checkpoint's own from its weights."""

    def __init__(self, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE, hidden: int = HIDDEN,
                 widths: tuple[int, ...] = WIDTHS) -> None:
        super().__init__()
        if len(widths) != len(LAYERS):
            raise ValueError(f"widths needs {len(LAYERS)} channel counts, got {len(widths)}")
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.hidden = int(hidden)
        self.widths = tuple(int(c) for c in widths)
        c_in = 6
        for (name, k, s), c_out, p in zip(LAYERS, self.widths, CONV_DROPOUT, strict=True):
            self.add_module(name, _block(c_in, c_out, k, s, p))
            c_in = c_out
        gh, gw = encoder_grid(self.input_size)
        self.lstm_input = c_in * gh * gw  # conv6 flattened (C, h, w)
        self.rnn = nn.LSTM(self.lstm_input, self.hidden, num_layers=LSTM_LAYERS, batch_first=True)
        self.rnn_drop_out = nn.Dropout(RNN_DROPOUT_OUT)
        self.linear = nn.Linear(self.hidden, 6)

    def encode(self, pairs: torch.Tensor) -> torch.Tensor:
        """(N, 6, H, W) stacked pairs -> conv6 output flattened, (N, C*h*w)."""
        x = pairs
        for name, _, _ in LAYERS:
            x = getattr(self, name)(x)
        return x.flatten(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The repository's own call: (B, T, 3, H, W) preprocessed frames -> (B, T-1, 6), one
        window from a zero state (frame t-1's channels before frame t's)."""
        b, t = x.shape[:2]
        pairs = torch.cat([x[:, :-1], x[:, 1:]], dim=2).flatten(0, 1)
        feats = self.encode(pairs).view(b, t - 1, -1)
        out, _ = self.rnn(feats)
        return self.linear(self.rnn_drop_out(out))


# -- the pose convention -----------------------------------------------------------------------------
def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """DeepVO-pytorch's Euler angles (..., 3) = (about y, about x, about z) to rotations (..., 3, 3),
    R = Ry(a0) Rx(a1) Rz(a2) (the inverse of helper.py's euler_from_matrix). Differentiable."""
    c, s = torch.cos(angles), torch.sin(angles)
    one, zero = torch.ones_like(c[..., 0]), torch.zeros_like(c[..., 0])

    def mat(rows):
        return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)

    ry = mat([[c[..., 0], zero, s[..., 0]], [zero, one, zero], [-s[..., 0], zero, c[..., 0]]])
    rx = mat([[one, zero, zero], [zero, c[..., 1], -s[..., 1]], [zero, s[..., 1], c[..., 1]]])
    rz = mat([[c[..., 2], -s[..., 2], zero], [s[..., 2], c[..., 2], zero], [zero, zero, one]])
    return ry @ rx @ rz


def pose_matrix(vec: torch.Tensor) -> torch.Tensor:
    """A 6-vector of the convention (Euler angles, translation), (..., 6), to a pose (..., 4, 4)."""
    rot = euler_to_matrix(vec[..., :3])
    top = torch.cat([rot, vec[..., 3:6, None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def _wrap(angle: float) -> float:
    """test.py's normalisation to [-pi, pi): (a + pi) % (2 pi) - pi."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def answers_like_test_py(natives: np.ndarray) -> np.ndarray:
    """The rows (N, 6) test.py writes to result/out_XX.txt: (angles, position) of every frame
    relative to the first, from per-frame native outputs (N-1, 12) (or the network's (N-1, 6));
    see :meth:`DeepVOPytorch.trajectory` for which native each frame uses."""
    natives = np.asarray(natives, dtype=np.float64)
    if natives.ndim != 2 or natives.shape[1] < 6:
        raise ValueError(f"natives must be (N-1, 12) (or (N-1, 6)), got shape {natives.shape}")
    answer = np.zeros((len(natives) + 1, 6))
    for k, out in enumerate(natives[:, :6], start=1):
        prev = answer[k - 1]
        if k < WINDOW:  # test.py: every step of the first window added as it is
            answer[k] = prev + out
            continue
        yaw = prev[0]  # yaw only: test.py's eulerAnglesToRotationMatrix([0, a[0], 0])
        c, s = math.cos(yaw), math.sin(yaw)
        location = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ out[3:]
        answer[k] = prev + np.concatenate([out[:3], location])
        answer[k, 0] = _wrap(answer[k, 0])
    return answer


# -- the protocol adapter ----------------------------------------------------------------------------
class DeepVOPytorch(nn.Module):
    """A DeepVO-pytorch network behind avo-xai's model protocol (:mod:`avo_xai.models.protocol`).

    - ``preprocess``: ((images - 0.5) - IMG_MEANS) / IMG_STDS per channel, params.py's order;
    - state: (h, c, cum): h and c (B, 2, hidden) batch first, cum (B, 6) the sum of the
      window's outputs so far (zero at the window start);
    - ``step`` -> native (B, 12): the network's output for the pair (t-1, t) (angle differences,
      translation difference in the window's first frame), then the running sum, which is frame t
      relative to the window's first frame;
    - ``to_xi`` -> the se(3) motion from t-1 to t (translation first).

    It runs the network in inference mode only (BatchNorm running statistics, dropout off):
    ``train()`` leaves it in eval mode.
    """

    context = ContextSpec("window", WINDOW)

    def __init__(self, net: DeepVOPytorchNet) -> None:
        super().__init__()
        self.net = net
        self.input_size = net.input_size
        self.register_buffer("img_means", torch.tensor(IMG_MEANS).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_stds", torch.tensor(IMG_STDS).view(1, 3, 1, 1), persistent=False)
        super().train(False)

    def train(self, mode: bool = True) -> DeepVOPytorch:
        # an explanation adapter: BatchNorm batch statistics or dropout would change the function
        return super().train(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The layout's own call (see :meth:`DeepVOPytorchNet.forward`)."""
        return self.net(x)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1], (N, 3, H, W) -> the network's input: minus 0.5, then per-channel
        (x - mean) / std with params.py's img_means / img_stds."""
        means = self.img_means.to(images.dtype)
        stds = self.img_stds.to(images.dtype)
        return ((images - 0.5) - means) / stds

    def initial_state(self, batch: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Zero (h, c), each (B, 2, hidden), and a zero running sum (B, 6)."""
        z = torch.zeros(batch, LSTM_LAYERS, self.net.hidden, dtype=like.dtype, device=like.device)
        return z, z.clone(), torch.zeros(batch, 6, dtype=like.dtype, device=like.device)

    def step(self, pair: torch.Tensor, state) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """(B, 6, H, W) preprocessed pair and the state before it -> native (B, 12), new state."""
        if state is None:
            state = self.initial_state(len(pair), pair)
        h, c, cum = state
        feats = self.net.encode(pair).unsqueeze(1)
        hc = (h.transpose(0, 1).contiguous(), c.transpose(0, 1).contiguous())
        # cuDNN's LSTM has no backward in eval mode: off around this call when gradients flow
        ctx = (torch.backends.cudnn.flags(enabled=False) if feats.is_cuda and torch.is_grad_enabled()
               else contextlib.nullcontext())
        with ctx:
            out, (h_n, c_n) = self.net.rnn(feats, hc)
        raw = self.net.linear(self.net.rnn_drop_out(out[:, 0]))
        cum = cum + raw
        return torch.cat([raw, cum], dim=1), (h_n.transpose(0, 1), c_n.transpose(0, 1), cum)

    def to_xi(self, native: torch.Tensor, reference: torch.Tensor | None = None) -> torch.Tensor:
        """xi (B, 6) of the motion from t-1 to t: log(inv(T(ref)) T(cur)), where cur is frame t
        relative to the window's first frame (native[:, 6:]) and ref frame t-1's (the reference's
        [:, 6:]; identity when reference is None: t-1 is the window's first frame). T builds the
        pose [Ry Rx Rz(angles) | translation] of the convention. Differentiable."""
        if native.shape[-1] != 12:
            raise ValueError(f"a DeepVO-pytorch native output has 12 columns (raw, window sum), "
                             f"got shape {tuple(native.shape)}")
        current = pose_matrix(native[..., 6:])
        if reference is None:
            return se3_log(current)
        return se3_log(se3_inverse(pose_matrix(reference[..., 6:])) @ current)

    def trajectory(self, xi: np.ndarray, natives: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Absolute poses (N, 4, 4), float64, as test.py composes them, P_0 = ``start``.

        ``natives[k]`` (only its first 6 columns, the network's output, are read) is the output
        of the step that ends at frame k+1 in frame k+1's window: for frames 1 .. WINDOW-1 the
        steps of the first window (frames 0 .. WINDOW-1), for a later frame the last step of the
        window of WINDOW frames that ends at it (what the window context pass returns). As in
        test.py, with a = (angles, position) and a_0 = 0: in the first window a_k = a_{k-1} +
        out_k; after it the output's translation is first rotated by Ry(a_{k-1}[0]) (the yaw of
        the frame before), then added, and a_k[0] is wrapped to [-pi, pi). Pose k is
        start @ [Ry Rx Rz(a_k[:3]) | a_k[3:]]. ``xi`` is not used (test.py does not compose se(3)).
        """
        if xi is not None and len(xi) != len(natives):
            raise ValueError(f"xi has {len(xi)} rows, natives {len(natives)}")
        answer = answers_like_test_py(natives)
        local = pose_matrix(torch.from_numpy(answer)).numpy()
        start = np.eye(4) if start is None else np.asarray(start, dtype=np.float64)
        return start @ local


# -- loading -----------------------------------------------------------------------------------------
#: bounds on what a file's shapes may ask for before the network is built (the original has an
#: LSTM of 1000 units on conv6's 1024 channels; its LSTM holds about 0.13 G weights at 184x608)
MAX_HIDDEN = 8192
MAX_WIDTH = 8192
MAX_LSTM_PARAMS = 1_000_000_000


def parse_deepvo_pytorch_spec(spec: str) -> tuple[Path, tuple[int, int]]:
    """``deepvo-pytorch:PATH[:HxW]`` -> (path, (H, W)); the size defaults to 184x608 (params.py)."""
    return parse_path_spec(spec, SPEC_PREFIX, DEFAULT_INPUT_SIZE, "PATH")


def _size_hint(width: int, channels: int, asked: tuple[int, int]) -> str:
    """Which input sizes give an LSTM input of ``width`` (a channels x h x w conv6 grid)."""
    if width % channels:
        return (f"which is not a multiple of conv6's {channels} channels: the file is not a "
                "DeepVO-pytorch model")
    cells = width // channels
    common = [f"{h}x{w}" for h, w in COMMON_SIZES if math.prod(encoder_grid((h, w))) == cells]
    if common:
        return f"it fits {' or '.join(common)} frames (a {cells}-cell conv6 grid)"
    aspect = asked[1] / asked[0]
    grids = [(g, cells // g) for g in range(1, cells + 1) if cells % g == 0]
    gh, gw = min(grids, key=lambda g: abs(math.log(g[1] / g[0] / aspect)))
    return (f"it fits a {gh}x{gw} conv6 grid, e.g. {64 * gh}x{64 * gw} frames (any HxW with "
            f"ceil(H/64)={gh}, ceil(W/64)={gw})")


def _unwrap(obj, path: Path) -> tuple[dict, str]:
    """The state_dict inside what torch.load returned, and where it was."""
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} holds a {type(obj).__name__}, not a DeepVO-pytorch state_dict; save "
                              "model.state_dict() as its main.py does")
    if "param_groups" in obj and "state" in obj:
        raise CheckpointError(f"{path} is an optimizer state (DeepVO-pytorch saves it as *.optimizer*); pass "
                              "the *.model* file")
    for key in ("state_dict", "model"):
        if isinstance(obj.get(key), dict):
            return obj[key], key
    return obj, ""


def _first(keys, n: int = 3) -> str:
    keys = sorted(keys)
    more = f" and {len(keys) - n} more" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


def load_deepvo_pytorch(path, input_size: tuple[int, int] = DEFAULT_INPUT_SIZE) -> tuple[DeepVOPytorch, ModelCard]:
    """Load a DeepVO-pytorch checkpoint (a raw state_dict, as its main.py saves, or a dict with
    a "state_dict" / "model" entry; a DataParallel ``module.`` prefix is removed) for frames of
    ``input_size`` (H, W). Keys must match the layout exactly (a file saved by PyTorch 0.4.0,
    without BatchNorm's ``num_batches_tracked``, is accepted: eval mode does not read it)."""
    from avo_xai._fs import sha256_of

    path = Path(path).expanduser()
    size = check_input_size(input_size, f"DeepVO-pytorch input size for {path}")
    if not path.is_file():
        raise CheckpointError(f"DeepVO-pytorch checkpoint {path} does not exist; give deepvo-pytorch:PATH[:HxW]")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # weights_only refuses pickled modules; corrupt files raise anything
        raise CheckpointError(f"{path} is not a readable PyTorch weights file ({type(err).__name__}); a "
                              "DeepVO-pytorch checkpoint is the model.state_dict() its main.py saves") from None
    state, container = _unwrap(obj, path)
    prefix = "module." if state and all(str(k).startswith("module.") for k in state) else ""
    state = {str(k)[len(prefix):]: v for k, v in state.items()}
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{path}: {_first(bad)} of the state_dict are not tensors; not a DeepVO-pytorch "
                              "checkpoint")
    # a saved state_dict holds its values: tensors whose shapes claim more than their storage
    # (stride 0, expanded) are not weights, and sizing a network from them would allocate that much
    hollow = [k for k, v in state.items() if v.numel() and v.untyped_storage().nbytes() < v.numel() * v.element_size()]
    if hollow:
        raise CheckpointError(f"{path}: {_first(hollow)} claim more values than the file stores (expanded "
                              "tensors); not a saved DeepVO-pytorch state_dict")
    check_batchnorm_statistics(state, str(path), DAMAGED)

    # strict keys against the repository's layout (widths do not change key names)
    expected = set(DeepVOPytorchNet((64, 64), hidden=1, widths=(1,) * len(LAYERS)).state_dict())
    filled = sorted(k for k in expected - set(state) if k.endswith(".num_batches_tracked"))
    missing = expected - set(state) - set(filled)
    unexpected = set(state) - expected
    if missing or unexpected:
        parts = ([f"missing {_first(missing)}"] if missing else []) + \
                ([f"unexpected {_first(unexpected)}"] if unexpected else [])
        raise CheckpointError(f"{path} is not a DeepVO-pytorch (ChiWeiHsiao) checkpoint: {'; '.join(parts)}; "
                              "pass the model.state_dict() its main.py saves")
    for key in filled:
        state[key] = torch.zeros((), dtype=torch.long)

    # the widths, hidden size and input size the file was built for
    widths = tuple(int(state[f"{name}.0.weight"].shape[0]) for name, _, _ in LAYERS)
    w_hh, w_ih = state["rnn.weight_hh_l0"], state["rnn.weight_ih_l0"]
    if w_hh.dim() != 2 or w_hh.shape[0] != 4 * w_hh.shape[1] or w_ih.dim() != 2:
        raise CheckpointError(f"{path}: rnn.weight_hh_l0 has shape {tuple(w_hh.shape)}, not (4*hidden, hidden) "
                              "of an LSTM; not a DeepVO-pytorch checkpoint")
    hidden = int(w_hh.shape[1])
    if not 1 <= hidden <= MAX_HIDDEN or not all(1 <= c <= MAX_WIDTH for c in widths):
        raise CheckpointError(f"{path}: the file's shapes give an LSTM of {hidden} units and conv widths "
                              f"{min(widths)}..{max(widths)}, outside any DeepVO-pytorch model (1..{MAX_HIDDEN} units, "
                              f"1..{MAX_WIDTH} channels); the file is damaged or of another architecture")
    lstm_params = 4 * hidden * (widths[-1] * math.prod(encoder_grid(size)) + hidden + 2) + 4 * hidden * (2 * hidden + 2)
    if lstm_params > MAX_LSTM_PARAMS:
        raise CheckpointError(f"{path}: at {size[0]}x{size[1]} its LSTM would hold {lstm_params / 1e9:.1f} G weights; "
                              "give the input size the model was trained at (deepvo-pytorch:PATH:HxW)")
    net = DeepVOPytorchNet(size, hidden=hidden, widths=widths)
    width = int(w_ih.shape[1])
    if width != net.lstm_input:
        raise CheckpointError(
            f"{path}: rnn.weight_ih_l0 takes {width} inputs but {size[0]}x{size[1]} frames give {net.lstm_input}; "
            f"{_size_hint(width, widths[-1], size)}; pass deepvo-pytorch:{path}:HxW with that size")
    own = net.state_dict()
    for key, ref in own.items():
        if tuple(state[key].shape) != tuple(ref.shape):
            raise CheckpointError(f"{path}: {key} has shape {tuple(state[key].shape)} where the DeepVO-pytorch layout "
                                  f"needs {tuple(ref.shape)}; the file is damaged or of another architecture")
        if state[key].is_floating_point() and not bool(torch.isfinite(state[key]).all()):
            raise CheckpointError(f"{path}: {key} holds NaN or infinite weights; use a checkpoint saved before "
                                  "training diverged")
    net.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=True)
    model = DeepVOPytorch(net).eval()
    card = ModelCard(
        kind="deepvo-pytorch", arch="deepvo-pytorch", path=path, sha256=sha256_of(path), input_size=size,
        target_cov=None,
        provenance={
            "source": "github.com/ChiWeiHsiao/DeepVO-pytorch", "file": str(path),
            "container": container or "state_dict", "stripped_prefix": prefix or None,
            "filled_num_batches_tracked": bool(filled), "hidden": hidden, "widths": list(widths),
            "lstm_input": width, "encoder_grid": list(encoder_grid(size)), "window": WINDOW,
            "native": "12: network output (Euler yxz differences, translation difference in the window's first "
                      "frame), then its running sum over the window",
            "preprocess": "((x - 0.5) - img_means) / img_stds", "img_means": list(IMG_MEANS),
            "img_stds": list(IMG_STDS)})
    return model, card


FAMILY = file_family(
    "deepvo-pytorch", SPEC_PREFIX, parse_deepvo_pytorch_spec, load_deepvo_pytorch,
    display=lambda spec, card: stem_name("deepvo-pytorch", card.path),
    help="deepvo-pytorch:PATH[:HxW], a state_dict of ChiWeiHsiao/DeepVO-pytorch (default 184x608)")
