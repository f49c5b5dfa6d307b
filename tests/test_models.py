"""AVO and DeepVO: architecture, recurrent API, checkpoints, FlowNetS import."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avo_xai.errors import CheckpointError
from avo_xai.models import CONFIGS, VONet
from avo_xai.models.vonet.attention import SelfAttention
from avo_xai.models.vonet.checkpoint import load_checkpoint, load_into, save_checkpoint
from avo_xai.models.vonet.config import FLOWNETS_LAYERS
from avo_xai.models.vonet.flownet import load_flownets_encoder

TINY = CONFIGS["tiny"]


def _count(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def test_paper_configuration_has_the_papers_size():
    avo, deepvo = VONet("avo", CONFIGS["paper"]), VONet("deepvo", CONFIGS["paper"])
    # FlowNetS encoder 24.06 M + 2x1024 LSTM 16.79 M + head; attention adds 4 1x1 convs
    assert round(_count(avo) / 1e6, 1) == 41.4
    assert round(_count(deepvo) / 1e6, 1) == 40.9
    att = avo.attention
    assert (att.query.out_channels, att.key.out_channels, att.value.out_channels) == (128, 128, 128)
    assert att.out.out_channels == 1024 and att.gamma.item() == 0.0
    assert [m.out_channels for m in (getattr(avo.encoder, n)[0] for n, *_ in FLOWNETS_LAYERS)] == \
        [c for _, c, _, _ in FLOWNETS_LAYERS]
    assert avo.lstm.hidden_size == 1024 and avo.lstm.num_layers == 2 and deepvo.attention is None


def test_encoder_layer_table_kernel_stride_padding():
    enc = VONet("deepvo", CONFIGS["paper"]).encoder
    for name, _, k, s in FLOWNETS_LAYERS:
        conv = getattr(enc, name)[0]
        assert conv.kernel_size == (k, k) and conv.stride == (s, s) and conv.padding == ((k - 1) // 2,) * 2
        assert conv.bias is None
    assert enc(torch.zeros(1, 6, 128, 416)).shape == (1, 1024, 2, 7)


def test_attention_rows_sum_to_one_and_heads_are_configurable():
    torch.manual_seed(0)
    att = SelfAttention(32, d_k=8, d_v=8, heads=3)
    x = torch.randn(2, 32, 3, 5)
    lam = att.attention_map(x)
    assert lam.shape == (2, 3, 15, 15)
    assert torch.allclose(lam.sum(-1), torch.ones(2, 3, 15))
    assert torch.equal(att(x), x)  # gamma = 0: the block starts as the identity
    with torch.no_grad():
        att.gamma.fill_(0.5)
    y = att(x)
    v = att.value(x).view(2, 3, 8, 15)
    o = (lam @ v.transpose(2, 3)).permute(0, 1, 3, 2).reshape(2, 24, 3, 5)
    assert torch.allclose(y, x + 0.5 * att.out(o), atol=1e-6)


def test_step_forward_and_run_sequence_agree():
    torch.manual_seed(1)
    model = VONet("avo", TINY).eval()
    with torch.no_grad():
        model.attention.gamma.fill_(0.3)
        pairs = torch.rand(2, 5, 6, *TINY.input_size) - 0.5
        xi_seq, final = model(pairs)
        out = model.run_sequence(pairs)
        state, steps = None, []
        for t in range(5):
            xi, state = model.step(pairs[:, t], state)
            steps.append(xi)
    assert torch.allclose(xi_seq, torch.stack(steps, 1), atol=1e-6)
    assert torch.allclose(out.xi, xi_seq, atol=1e-6)
    assert torch.allclose(out.final[0], final[0], atol=1e-6)
    # the stored state before step 3 reproduces step 3 when fed back in
    with torch.no_grad():
        xi3, _ = model.step(pairs[:, 3], out.state_before(3))
    assert torch.allclose(xi3, xi_seq[:, 3], atol=1e-6)
    assert out.h.shape == (2, 5, TINY.lstm_layers, TINY.lstm_hidden)


def test_gray_input_replicated_gives_equal_channels():
    from avo_xai.data.frames import to_image

    gray = np.random.default_rng(0).integers(0, 256, (40, 120, 3), dtype=np.uint8)
    gray[..., 1] = gray[..., 0]
    gray[..., 2] = gray[..., 0]
    x = to_image(gray, (32, 104))
    assert x.shape == (3, 32, 104) and np.allclose(x[0], x[1]) and 0.0 <= x.min() and x.max() <= 1.0


def test_checkpoint_round_trip_and_wrong_architecture(tmp_path):
    torch.manual_seed(2)
    model = VONet("avo", TINY)
    model.set_target_statistics(torch.arange(6.0), torch.ones(6) * 2)
    cov = np.diag(np.arange(1.0, 7.0))
    path = tmp_path / "m.pt"
    sha = save_checkpoint(path, model, np.arange(6.0), cov, {"data": "unit test", "epochs": 3})
    ckpt = load_checkpoint(path)
    assert ckpt.sha256 == sha and ckpt.arch == "avo" and ckpt.config == TINY
    assert np.allclose(ckpt.target_cov, cov) and ckpt.provenance["epochs"] == 3
    assert ckpt.normalisation["offset"] == -0.5
    rebuilt = ckpt.build_model()
    x = torch.rand(1, 2, 6, *TINY.input_size) - 0.5
    with torch.no_grad():
        assert torch.allclose(rebuilt(x)[0], model.eval()(x)[0])
    with pytest.raises(CheckpointError, match="avo/tiny.*deepvo/tiny"):
        load_into(VONet("deepvo", TINY), ckpt)
    with pytest.raises(CheckpointError, match="avo/tiny.*avo/small"):
        load_into(VONet("avo", CONFIGS["small"]), ckpt)
    with pytest.raises(CheckpointError, match="holds a avo model, not deepvo"):
        load_checkpoint(path, arch="deepvo")


def test_bad_checkpoints_get_one_line_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_checkpoint(tmp_path / "text.pt")
    torch.save({"state_dict": {"w": torch.zeros(2)}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an avo-xai VO checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    model = VONet("deepvo", TINY)
    with torch.no_grad():
        model.head.weight.fill_(float("nan"))
    save_checkpoint(tmp_path / "nan.pt", model, np.zeros(6), np.eye(6), {})
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(tmp_path / "nan.pt")


def _flownets_bn_state(width_model: VONet) -> dict:
    """A state dict in FlowNetPytorch's flownets_bn layout (encoder + decoder keys)."""
    state = {}
    c_in = 6
    torch.manual_seed(3)
    for (name, c_out, k, _), c in zip(FLOWNETS_LAYERS, width_model.config.channels()):
        state[f"{name}.0.weight"] = torch.randn(c, c_in, k, k)
        state[f"{name}.1.weight"] = torch.rand(c)
        state[f"{name}.1.bias"] = torch.randn(c)
        state[f"{name}.1.running_mean"] = torch.randn(c)
        state[f"{name}.1.running_var"] = torch.rand(c) + 0.5
        state[f"{name}.1.num_batches_tracked"] = torch.tensor(100)
        c_in = c
    state["deconv5.0.weight"] = torch.zeros(4, 4, 4, 4)
    state["predict_flow6.weight"] = torch.zeros(2, 4, 3, 3)
    state["upsampled_flow6_to_5.weight"] = torch.zeros(2, 2, 4, 4)
    return {"arch": "flownets_bn", "div_flow": 20, "state_dict": state}


def test_flownets_import_is_strict(tmp_path):
    model = VONet("avo", TINY)
    data = _flownets_bn_state(model)
    torch.save(data, tmp_path / "flownets_bn_EPE2.459.pth")
    loaded = load_flownets_encoder(model, tmp_path / "flownets_bn_EPE2.459.pth")
    assert loaded[0] == "conv1" and len(loaded) == 10
    assert torch.equal(model.encoder.conv4_1[0].weight, data["state_dict"]["conv4_1.0.weight"])
    assert torch.equal(model.encoder.conv6_1[1].running_var, data["state_dict"]["conv6_1.1.running_var"])
    broken = {k: v for k, v in data["state_dict"].items() if k != "conv3_1.1.running_mean"}
    broken["conv7.0.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match=r"missing keys \['conv3_1.1.running_mean'\].*unexpected keys \['conv7.0.weight'\]"):
        load_flownets_encoder(model, {"state_dict": broken})
    with pytest.raises(CheckpointError, match="shape"):
        load_flownets_encoder(VONet("avo", CONFIGS["small"]), data)
