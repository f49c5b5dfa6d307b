"""The paper's loss, window sampling, the training loop (resume, early stop, provenance)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from avo_xai.geometry import se3_exp, se3_log
from avo_xai.models.vonet.checkpoint import load_checkpoint
from avo_xai.models.vonet.config import CONFIGS
from avo_xai.training.data import WindowSampler, load_sequence_data, make_batch
from avo_xai.training.loss import LearnedAxisWeights, PaperLoss, geodesic_residual, target_statistics
from avo_xai.training.trainer import TrainSettings, state_path, train


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    from avo_xai.data.synthetic import SequenceSpec, write_sequence

    root = tmp_path_factory.mktemp("train-data")
    for seq in ("00", "01"):
        write_sequence(SequenceSpec(seq=seq, n_frames=60, height=64, width=208, seed=3), root, workers=1,
                       progress=False)
    return root


def test_loss_is_the_papers_quadratic_form():
    rng = np.random.default_rng(0)
    xi_star = rng.normal(scale=[0.02, 0.01, 0.5, 0.002, 0.02, 0.002], size=(200, 6))
    mean, cov = target_statistics(xi_star)
    assert np.allclose(cov, np.cov(xi_star.T, ddof=1)) and np.allclose(mean, xi_star.mean(0))
    T_star = torch.as_tensor(se3_exp(xi_star[:5]))
    crit = PaperLoss(cov).double()
    assert torch.allclose(crit(torch.as_tensor(xi_star[:5]), T_star), torch.zeros(5, dtype=torch.float64), atol=1e-10)
    xi = torch.as_tensor(xi_star[:5] + rng.normal(scale=0.01, size=(5, 6)))
    g = se3_log(se3_exp(xi) @ torch.linalg.inv(T_star))
    expected = 0.5 * torch.einsum("bi,ij,bj->b", g, torch.as_tensor(np.linalg.inv(cov)), g)
    assert torch.allclose(crit(xi, T_star), expected, rtol=1e-5)
    assert torch.allclose(geodesic_residual(xi, T_star), g, atol=1e-9)


def test_learned_axis_weights_start_as_the_papers_loss_and_settle_at_the_residual_spread():
    rng = np.random.default_rng(1)
    target_std = np.array([0.01, 0.01, 0.4, 0.002, 0.02, 0.002])
    mean, cov = target_statistics(rng.normal(scale=target_std, size=(500, 6)))
    T_star = torch.as_tensor(se3_exp(rng.normal(scale=target_std, size=(400, 6))))
    # a model that misses sway by its whole spread but yaw by a tenth of it
    miss = np.array([1.0, 1.0, 0.2, 0.5, 0.1, 0.8]) * np.sqrt(np.diag(cov))
    g = torch.as_tensor(rng.normal(scale=miss, size=(400, 6)))
    xi = se3_log(se3_exp(g) @ T_star)
    learned, paper = LearnedAxisWeights(cov).double(), PaperLoss(cov).double()
    assert torch.allclose(learned(xi, T_star), paper(xi, T_star), rtol=1e-5)  # s = 0: the paper's loss
    opt = torch.optim.Adam(learned.parameters(), lr=0.05)
    for _ in range(600):
        opt.zero_grad()
        learned(xi, T_star).mean().backward()
        opt.step()
    # the optimum of the likelihood is the residual's spread per whitened axis
    assert np.allclose(learned.axis_scales(), [1.0, 1.0, 0.2, 0.5, 0.1, 0.8], rtol=0.12, atol=0.02)
    weights = torch.exp(-learned.log_var.detach())
    assert weights[4] > 50 * weights[0]  # yaw now outweighs sway, per unit of whitened error


def test_window_sampler_holds_out_validation_blocks():
    sampler = WindowSampler([300, 200], min_len=2, max_len=6, batch_size=4, val_fraction=0.05, block=25, seed=1)
    assert sampler.n_val_pairs == 25  # 5 % of 20 blocks = 1 block
    val = {(s, k) for s, a, b in sampler.val_blocks for k in range(a, b)}
    lengths = set()
    for epoch in range(3):
        batches = sampler.train_batches(epoch)
        assert sum(len(b) * b[0].length for b in batches) >= sampler.n_train_pairs
        for batch in batches:
            assert len({w.length for w in batch}) == 1
            lengths.add(batch[0].length)
            for w in batch:
                assert not any((w.seq, k) in val for k in range(w.start, w.start + w.length))
    assert lengths == {2, 3, 4, 5, 6}  # random lengths
    assert sampler.train_batches(0)[0] != sampler.train_batches(1)[0]  # reshuffled every epoch
    assert all(w.seq == sampler.val_blocks[0][0] for b in sampler.val_batches() for w in b)


def test_mirrored_window_mirrors_the_motion(synth_root):
    data = [load_sequence_data(synth_root, "00", (32, 104), progress=False)]
    sampler = WindowSampler([data[0].n_pairs], 3, 3, 1, 0.0, seed=0)
    w = sampler.train_batches(0)[0]
    pairs, T = make_batch(data, w)
    fpairs, fT = make_batch(data, w, flip=np.array([True]))
    assert torch.equal(fpairs, pairs.flip(-1))
    xi, fxi = se3_log(T.double()), se3_log(fT.double())
    assert torch.allclose(fxi, xi * torch.tensor([-1.0, 1, 1, 1, -1, -1], dtype=torch.float64), atol=1e-6)


def test_skipping_windows_take_every_other_frame_and_compose_the_motion(synth_root):
    from avo_xai.data.kitti import KittiOdometry

    data = [load_sequence_data(synth_root, "00", (32, 104), progress=False)]
    sampler = WindowSampler([data[0].n_pairs], 3, 3, 2, 0.0, seed=0, skip=1.0)
    w = sampler.train_batches(0)[0][0]
    assert (w.stride, w.span) == (2, 6)
    pairs, T = make_batch(data, [w])
    frames = data[0].frames.float() / 255 - 0.5
    for k in range(3):
        assert torch.equal(pairs[0, k, :3], frames[w.start + 2 * k])
        assert torch.equal(pairs[0, k, 3:], frames[w.start + 2 * k + 2])
    poses = KittiOdometry(synth_root).sequence("00").poses
    for k in range(3):
        a = w.start + 2 * k
        expected = np.linalg.inv(poses[a]) @ poses[a + 2]
        assert np.allclose(T[0, k].double().numpy(), expected, atol=1e-5)
    # without skip every window is consecutive
    plain = WindowSampler([data[0].n_pairs], 3, 3, 2, 0.0, seed=0)
    assert {win.stride for b in plain.train_batches(0) for win in b} == {1}


def test_gray_windows_look_like_a_gray_camera(synth_root):
    data = [load_sequence_data(synth_root, "00", (32, 104), progress=False)]
    sampler = WindowSampler([data[0].n_pairs], 3, 3, 2, 0.0, seed=0)
    w = sampler.train_batches(0)[0]
    colour, T = make_batch(data, w)
    gray, T_gray = make_batch(data, w, gray=np.array([True, False]))
    assert torch.equal(T, T_gray) and torch.equal(gray[1], colour[1])
    assert torch.equal(gray[0, :, 0], gray[0, :, 1]) and torch.equal(gray[0, :, 0], gray[0, :, 2])
    luma = 0.299 * (colour[0, :, 0] + 0.5) + 0.587 * (colour[0, :, 1] + 0.5) + 0.114 * (colour[0, :, 2] + 0.5)
    assert torch.allclose(gray[0, :, 0] + 0.5, luma, atol=1e-6)


def test_a_photometric_window_keeps_its_motion_and_stays_an_image(synth_root):
    from avo_xai.training.data import Photometric

    data = [load_sequence_data(synth_root, "00", (32, 104), progress=False)]
    w = WindowSampler([data[0].n_pairs], 3, 3, 1, 0.0, seed=0).train_batches(0)[0]
    camera = Photometric.draw(np.random.default_rng(3))
    plain, T = make_batch(data, w)
    seen, T_seen = make_batch(data, w, photometric=[camera])
    assert torch.equal(T, T_seen) and not torch.equal(plain, seen)
    assert seen.min() >= -0.5 and seen.max() <= 0.5  # still images in [0, 1], minus 0.5
    again, _ = make_batch(data, w, photometric=[camera])
    assert torch.equal(seen, again)  # the noise is the window's own, seeded
    same = Photometric()
    assert torch.equal(make_batch(data, w, photometric=[same])[0], plain)


def test_edited_steps_show_what_their_target_says(synth_root):
    """Static, reversed and black pairs and dropped frames: the pair of each step and its target
    agree (frame t twice: no motion; (t, t-1): the inverse; black: none; a dropped frame: the
    composed motion over two frames), and validation draws the same edits every time."""
    from avo_xai.data.kitti import KittiOdometry
    from avo_xai.training.data import PairEdits

    data = [load_sequence_data(synth_root, "00", (32, 104), progress=False)]
    edits = PairEdits(static=0.2, reversed=0.2, black=0.1, drop=0.3)
    sampler = WindowSampler([data[0].n_pairs], 6, 6, 8, 0.2, seed=0, edits=edits)
    windows = [w for b in sampler.train_batches(0) for w in b]
    kinds = {k for w in windows for k in (w.edits or ())}
    assert kinds == {"", "static", "reversed", "black"}
    assert any(w.offsets is not None and w.span > w.length for w in windows)
    frames = data[0].frames.float() / 255 - 0.5
    poses = KittiOdometry(synth_root).sequence("00").poses
    for w in windows[:8]:
        pairs, T = make_batch(data, [w])
        idx = [w.start + o for o in w.frame_offsets()]
        for j, kind in enumerate(w.edits or ("",) * w.length):
            a, b = idx[j], idx[j + 1]
            motion = np.linalg.inv(poses[a]) @ poses[b]
            want_pair = {"": (a, b), "static": (b, b), "reversed": (b, a)}.get(kind)
            if want_pair is None:  # black
                assert torch.all(pairs[0, j] == -0.5)
            else:
                assert torch.equal(pairs[0, j, :3], frames[want_pair[0]])
                assert torch.equal(pairs[0, j, 3:], frames[want_pair[1]])
            want = {"": motion, "reversed": np.linalg.inv(motion)}.get(kind, np.eye(4))
            assert np.allclose(T[0, j].double().numpy(), want, atol=1e-5), (kind, j)
    val = [w.edits for b in sampler.val_batches() for w in b]
    assert val == [w.edits for b in sampler.val_batches() for w in b] and any(val)
    assert all(w.offsets is None for b in sampler.val_batches() for w in b)  # the tiling keeps every frame
    with pytest.raises(ValueError, match="sum to more than 1"):
        PairEdits(static=0.6, reversed=0.5)


def test_static_views_show_two_identical_frames_of_a_new_view_with_no_motion(synth_root):
    """A static step with a view: both halves equal, a view other than the plain frame, the same
    view each time the window is made, a zero-motion target; without --static-views no step
    gets one and the sampler draws the windows it drew before."""
    from avo_xai.training.data import PairEdits

    data = [load_sequence_data(synth_root, "00", (32, 104), progress=False)]
    edits = PairEdits(static=0.5, static_views=1.0)
    sampler = WindowSampler([data[0].n_pairs], 6, 6, 8, 0.2, seed=0, edits=edits)
    windows = [w for b in sampler.train_batches(0) for w in b]
    with_views = [w for w in windows if w.views is not None]
    assert with_views
    frames = data[0].frames.float() / 255 - 0.5
    for w in with_views[:4]:
        assert all((v >= 0) == (k == "static") for k, v in zip(w.edits, w.views))
        pairs, T = make_batch(data, [w])
        again, _ = make_batch(data, [w])
        assert torch.equal(pairs, again)
        idx = [w.start + o for o in w.frame_offsets()]
        for j, kind in enumerate(w.edits):
            if kind != "static":
                continue
            assert torch.equal(pairs[0, j, :3], pairs[0, j, 3:])
            assert (pairs[0, j, :3] - frames[idx[j + 1]]).abs().mean() > 0.01
            assert -0.5 <= float(pairs[0, j].min()) and float(pairs[0, j].max()) <= 0.5
            assert torch.equal(T[0, j], torch.eye(4))
    plain = WindowSampler([data[0].n_pairs], 6, 6, 8, 0.2, seed=0, edits=PairEdits(static=0.5))
    drawn = [w for b in plain.train_batches(0) for w in b]
    assert all(w.views is None for w in drawn)
    assert [(w.start, w.edits) for w in drawn] == [(w.start, w.edits) for w in windows]
    with pytest.raises(ValueError, match="static_views"):
        PairEdits(static=0.5, static_views=1.5)


@pytest.mark.slow
def test_training_writes_a_checkpoint_and_resumes(synth_root, tmp_path):
    settings = TrainSettings(arch="avo", config=CONFIGS["tiny"], train_seqs=("00", "01"), data_root=str(synth_root),
                             data_label="unit-test synthetic", epochs=1, batch_size=4, min_len=2, max_len=4,
                             lr=1e-3, patience=3, seed=0, threads=1)
    out = tmp_path / "m.pt"
    first = train(settings, out, progress=False)
    assert first.epochs_run == 1 and np.isfinite(first.best_val_loss)
    ckpt = load_checkpoint(out)
    prov = ckpt.provenance
    assert ckpt.arch == "avo" and prov["train_seqs"] == ["00", "01"] and prov["epochs"] == 1
    assert prov["data"] == "unit-test synthetic" and prov["settings"]["lr"] == 1e-3
    assert ckpt.target_cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(ckpt.target_cov) > 0)
    assert state_path(out).is_file()
    more = TrainSettings(**{**settings.__dict__, "epochs": 2})
    with pytest.raises(Exception, match="other settings"):
        train(more, out, resume=True, progress=False)
    # same settings but more epochs: resume continues at epoch 2
    state = torch.load(state_path(out), weights_only=True)
    state["settings"]["epochs"] = 2
    # a state written before a knob existed resumes while the knob keeps its default, not after
    del state["settings"]["static_views"]
    torch.save(state, state_path(out))
    with pytest.raises(Exception, match="other settings"):
        train(TrainSettings(**{**more.__dict__, "static_views": 0.5}), out, resume=True, progress=False)
    second = train(more, out, resume=True, progress=False)
    assert [h["epoch"] for h in second.history] == [1, 2]
    # resumed seconds continue the first run's clock
    assert second.history[1]["seconds"] >= second.history[0]["seconds"]
    # fine-tuning starts from the checkpoint's weights and records where they came from
    tuned = TrainSettings(**{**settings.__dict__, "init": str(out), "lr": 1e-5})
    ft = train(tuned, tmp_path / "ft.pt", progress=False)
    assert ft.history[0]["val_loss"] < first.history[0]["val_loss"] * 1.5
    init = load_checkpoint(tmp_path / "ft.pt").provenance["init"]
    assert init["sha256"] == load_checkpoint(out).sha256 and init["epochs"] == 2
    from avo_xai.models.vonet.zoo import training_stages

    stages = training_stages(load_checkpoint(tmp_path / "ft.pt").provenance)
    assert [st["epochs"] for st in stages] == [2, 1] and stages[1]["settings"]["init"] == str(out)
    other_split = TrainSettings(**{**tuned.__dict__, "seed": 5, "epochs": 1})
    with pytest.warns(UserWarning, match="another validation split"):
        train(other_split, tmp_path / "ft5.pt", progress=False)
    # fine-tuning at another input size starts from the same weights; plain loading still refuses
    larger = TrainSettings(**{**tuned.__dict__, "config": CONFIGS["tiny"].with_input_size((48, 160))})
    train(larger, tmp_path / "ft48.pt", progress=False)
    big = load_checkpoint(tmp_path / "ft48.pt")
    assert big.config.input_size == (48, 160) and big.provenance["init"]["sha256"] == init["sha256"]
    from avo_xai.models.vonet.checkpoint import load_into
    from avo_xai.models.vonet.network import VONet

    with pytest.raises(Exception, match="input 32x104"):
        load_into(VONet("avo", CONFIGS["tiny"].with_input_size((48, 160))), load_checkpoint(out))
    wrong = TrainSettings(**{**settings.__dict__, "arch": "deepvo", "init": str(out)})
    with pytest.raises(Exception, match="avo"):
        train(wrong, tmp_path / "w.pt", progress=False)
    # the seed makes the run reproducible
    again = train(settings, tmp_path / "n.pt", progress=False)
    assert again.history[0]["val_loss"] == pytest.approx(first.history[0]["val_loss"], rel=1e-6)


@pytest.mark.slow
def test_learned_loss_weighting_trains_resumes_and_reports_the_papers_loss(synth_root, tmp_path):
    settings = TrainSettings(arch="deepvo", config=CONFIGS["tiny"], train_seqs=("00",), data_root=str(synth_root),
                             data_label="unit-test synthetic", epochs=1, batch_size=4, min_len=1, max_len=2,
                             lr=1e-3, seed=0, threads=1, loss_weighting="learned")
    out = tmp_path / "lw.pt"
    first = train(settings, out, progress=False)
    h = first.history[0]
    assert np.isfinite(h["val_paper_loss"]) and h["val_paper_loss"] != h["val_loss"]
    assert len(h["axis_scales"]) == 6 and h["axis_scales"] != [1.0] * 6  # the variances moved
    assert load_checkpoint(out).provenance["settings"]["loss_weighting"] == "learned"
    state = torch.load(state_path(out), weights_only=True)
    assert torch.equal(torch.exp(0.5 * state["criterion"]["log_var"]).round(decimals=5),
                       torch.tensor(h["axis_scales"]))
    state["settings"]["epochs"] = 2
    torch.save(state, state_path(out))
    second = train(TrainSettings(**{**settings.__dict__, "epochs": 2}), out, resume=True, progress=False)
    assert [e["epoch"] for e in second.history] == [1, 2] and second.history[1]["axis_scales"] != h["axis_scales"]
    # with a warm-up the precisions wait: the first epoch is the paper's loss exactly
    waited = train(TrainSettings(**{**settings.__dict__, "weight_warmup": 1}), tmp_path / "w.pt", progress=False)
    assert waited.history[0]["axis_scales"] == [1.0] * 6
    assert waited.history[0]["val_loss"] == pytest.approx(waited.history[0]["val_paper_loss"], rel=1e-5)
    # the paper's weighting records itself (and no extra history fields)
    plain = train(TrainSettings(**{**settings.__dict__, "loss_weighting": "paper"}), tmp_path / "p.pt", progress=False)
    assert load_checkpoint(tmp_path / "p.pt").provenance["settings"]["loss_weighting"] == "paper"
    assert "val_paper_loss" not in plain.history[0]
    with pytest.raises(Exception, match="unknown loss weighting"):
        train(TrainSettings(**{**settings.__dict__, "loss_weighting": "l1"}), tmp_path / "x.pt", progress=False)


def test_bf16_encoder_autocast_keeps_the_pose_in_float32():
    from avo_xai.models.vonet.network import VONet

    torch.manual_seed(0)
    model = VONet("avo", CONFIGS["tiny"]).eval()
    pairs = torch.rand(2, 3, 6, 32, 104) - 0.5
    with torch.no_grad():
        exact, _ = model(pairs)
        mixed, _ = model(pairs, encoder_dtype=torch.bfloat16)
        feats = model.features(pairs.flatten(0, 1))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model.features(pairs.flatten(0, 1))
    assert mixed.dtype == torch.float32
    assert not torch.equal(mixed, exact) and not torch.equal(low, feats)  # the encoder really ran in bfloat16
    assert torch.allclose(mixed, exact, rtol=0.05, atol=0.05 * float(exact.abs().max()))
    assert float((low.float() - feats).norm() / feats.norm()) < 0.02


@pytest.mark.filterwarnings("ignore:--precision bf16 on a CPU without")  # the warning has its own test
@pytest.mark.slow
def test_ema_training_validates_and_saves_the_averaged_weights(synth_root, tmp_path):
    settings = TrainSettings(arch="deepvo", config=CONFIGS["tiny"], train_seqs=("00", "01"), data_root=str(synth_root),
                             data_label="unit-test synthetic", epochs=1, batch_size=4, min_len=1, max_len=2,
                             lr=1e-3, seed=0, threads=1, precision="bf16", ema=0.9)
    out = tmp_path / "ema.pt"
    train(settings, out, progress=False)
    state = torch.load(state_path(out), weights_only=True)
    saved = load_checkpoint(out).state_dict
    averaged = {k.removeprefix("module."): v for k, v in state["ema"].items() if k.startswith("module.")}
    assert set(averaged) == set(saved)
    for key, value in saved.items():
        assert torch.equal(value, averaged[key]), key  # the checkpoint holds the average ...
    assert any(not torch.equal(saved[k], state["model"][k]) for k in saved)  # ... not the last weights
    assert load_checkpoint(out).provenance["settings"]["ema"] == 0.9
    assert load_checkpoint(out).provenance["settings"]["precision"] == "bf16"
    more = TrainSettings(**{**settings.__dict__, "epochs": 2})
    state["settings"]["epochs"] = 2
    torch.save(state, state_path(out))
    assert [h["epoch"] for h in train(more, out, resume=True, progress=False).history] == [1, 2]
    with pytest.raises(Exception, match="precision"):
        train(TrainSettings(**{**settings.__dict__, "precision": "fp8"}), tmp_path / "x.pt", progress=False)


def test_bf16_on_a_cpu_without_native_bfloat16_warns_before_training(synth_root, tmp_path, monkeypatch):
    from avo_xai.training import trainer

    settings = TrainSettings(arch="deepvo", config=CONFIGS["tiny"], train_seqs=("00",), data_root=str(synth_root),
                             data_label="unit-test synthetic", epochs=1, batch_size=4, min_len=1, max_len=2,
                             lr=1e-3, seed=0, threads=1, precision="bf16")
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    assert trainer.cpu_has_native_bf16() is False
    with pytest.warns(UserWarning, match="AMX or AVX512-BF16"):
        train(settings, tmp_path / "slow.pt", progress=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    assert trainer.cpu_has_native_bf16() is True
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(settings, tmp_path / "fast.pt", progress=False)
    assert not [w for w in caught if "AVX512-BF16" in str(w.message)]
    fp32 = TrainSettings(**{**settings.__dict__, "precision": "fp32"})
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(fp32, tmp_path / "plain.pt", progress=False)
    assert not [w for w in caught if "AVX512-BF16" in str(w.message)]


@pytest.mark.slow
def test_extra_roots_join_the_training_set(synth_root, tmp_path_factory, tmp_path):
    from avo_xai.data.synthetic import SequenceSpec, write_sequence

    other = tmp_path_factory.mktemp("train-data-other")
    for seq in ("00", "01"):
        write_sequence(SequenceSpec(seq=seq, n_frames=60, height=64, width=208, seed=4), other, workers=1,
                       progress=False)
    base = TrainSettings(arch="deepvo", config=CONFIGS["tiny"], train_seqs=("00", "01"), data_root=str(synth_root),
                         data_label="unit-test synthetic", epochs=1, batch_size=4, min_len=1, max_len=2,
                         lr=1e-3, seed=0, threads=1)
    train(base, tmp_path / "one.pt", progress=False)
    both = TrainSettings(**{**base.__dict__, "extra_roots": (str(other),)})
    train(both, tmp_path / "two.pt", progress=False)
    one, two = (load_checkpoint(tmp_path / n).provenance for n in ("one.pt", "two.pt"))
    assert one["n_train_pairs"] + one["n_val_pairs"] == 2 * 59
    assert two["n_train_pairs"] + two["n_val_pairs"] == 4 * 59
    assert two["extra_roots"] == [str(other)] and two["settings"]["extra_roots"] == [str(other)]
    # every setting is recorded, the defaults too
    assert one["settings"]["extra_roots"] == [] and one["settings"]["precision"] == "fp32"


@pytest.mark.slow
def test_train_cli_extra_seeds_render_more_builtin_worlds(synth_root, tmp_path, monkeypatch, capsys):
    from avo_xai.cli.main import main
    from avo_xai.data import builtin

    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(builtin.BUILTIN_FRAMES, "04", 24)
    common = ["train", "--model", "deepvo", "--config", "tiny", "--train-seqs", "04", "--epochs", "1",
              "--batch-size", "4", "--min-len", "1", "--max-len", "2", "--threads", "1"]
    assert main(common + ["--extra-seeds", "7", "--out", str(tmp_path / "d.pt")]) == 0, capsys.readouterr().err
    prov = load_checkpoint(tmp_path / "d.pt").provenance
    assert prov["data"] == f"built-in synthetic data (seeds {builtin.BUILTIN_SEED}, 7)"
    assert prov["extra_roots"] == [str(builtin.builtin_dir(7))]
    assert builtin.read_summary(builtin.builtin_dir(7), "04").seed == 7
    assert prov["n_train_pairs"] + prov["n_val_pairs"] == 2 * 23
    capsys.readouterr()
    assert main(common + ["--extra-seeds", str(builtin.BUILTIN_SEED), "--out", str(tmp_path / "x.pt")]) == 1
    assert "must differ" in capsys.readouterr().err
    kitti = [a if a != "04" else "00" for a in common]
    assert main(kitti + ["--extra-seeds", "7", "--kitti-root", str(synth_root), "--out", str(tmp_path / "x.pt")]) == 1
    assert "does not combine with --kitti-root" in capsys.readouterr().err


@pytest.mark.slow
def test_train_cli_on_kitti_layout(synth_root, tmp_path, capsys, monkeypatch):
    from avo_xai.cli.main import main

    # a CPU without hardware bfloat16: the CLI says so in one line and still trains
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    rc = main(["train", "--model", "deepvo", "--config", "tiny", "--kitti-root", str(synth_root), "--train-seqs",
               "00,01", "--epochs", "1", "--batch-size", "4", "--min-len", "2", "--max-len", "3", "--threads", "1",
               "--precision", "bf16", "--out", str(tmp_path / "d.pt")])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "trained deepvo/tiny" in captured.out
    warned = [ln for ln in captured.err.splitlines() if "AVX512-BF16" in ln]
    assert len(warned) == 1 and warned[0].startswith("avo-xai: warning: --precision bf16"), captured.err
    assert main(["train", "--model", "avo", "--config", "huge", "--out", str(tmp_path / "x.pt")]) == 1
    assert "unknown model configuration" in capsys.readouterr().err
