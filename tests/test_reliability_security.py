"""Files from elsewhere are data, never code; malformed ones are refused in one line (issue 13).

The training state is loaded weights-only, so a crafted pickle does not run; checkpoints are
validated field by field, so a broken covariance cannot turn into a loss of 3.5e9 with negative
shares; attribution frames are read without unpickling.
"""

from __future__ import annotations

import json
import os
import pickle
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch

from avo_xai.attribution.result import AttributionResult, FrameAttribution
from avo_xai.errors import AvoXaiError, CheckpointError, DataError, ResultError
from avo_xai.models.vonet.checkpoint import load_checkpoint
from avo_xai.models.vonet.config import CONFIGS
from avo_xai.training import trainer
from avo_xai.training.trainer import TrainSettings, read_state, state_path, train

AFRESH = "delete it and start afresh without --resume"


class _RunsShell:
    """Unpickles into ``os.system(command)``: what a tampered file does to a full unpickler."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


class _WritesFile:
    """Unpickles into ``open(path, "w")``: creates the file."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def _payloads(marker: Path) -> dict[str, object]:
    return {"os.system": _RunsShell(f"touch {shlex.quote(str(marker))}"), "open": _WritesFile(marker)}


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    from avo_xai.data.synthetic import SequenceSpec, write_sequence

    root = tmp_path_factory.mktemp("rs-data")
    write_sequence(SequenceSpec(seq="00", n_frames=40, height=64, width=208, seed=3), root, workers=1,
                   progress=False)
    return root


def _settings(root, **kw) -> TrainSettings:
    return TrainSettings(**{"arch": "deepvo", "config": CONFIGS["tiny"], "train_seqs": ("00",), "data_root": str(root),
                            "data_label": "unit-test synthetic", "epochs": 1, "batch_size": 4, "min_len": 1,
                            "max_len": 2, "lr": 1e-3, "seed": 0, "threads": 1} | kw)


@pytest.fixture(scope="module")
def trained(synth_root, tmp_path_factory) -> tuple[TrainSettings, Path]:
    """One epoch of a tiny run: its settings and the checkpoint beside its state."""
    out = tmp_path_factory.mktemp("rs-run") / "m.pt"
    settings = _settings(synth_root)
    train(settings, out, progress=False)
    return settings, out


def _one_line_error(capsys, *needles: str) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("avo-xai: error: "), lines
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _train_cli(root: Path, out: Path) -> list[str]:
    return ["train", "--model", "deepvo", "--config", "tiny", "--kitti-root", str(root), "--train-seqs", "00",
            "--epochs", "1", "--batch-size", "4", "--min-len", "1", "--max-len", "2", "--threads", "1",
            "--resume", "--out", str(out)]


# --- the training state --------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["os.system", "open"])
def test_a_malicious_training_state_is_refused_without_running(kind, trained, synth_root, tmp_path, capsys):
    from avo_xai.cli.main import main

    settings, good = trained
    marker, control = tmp_path / "ran", tmp_path / "control"
    # the payload is live: a full unpickler runs it
    opened = pickle.loads(pickle.dumps(_payloads(control)[kind]))
    if hasattr(opened, "close"):
        opened.close()
    assert control.exists()
    state = read_state(state_path(good))
    state["settings"] = _payloads(marker)[kind]
    out = tmp_path / "m.pt"
    torch.save(state, state_path(out))
    with pytest.raises(AvoXaiError) as err:
        train(settings, out, resume=True, progress=False)
    assert not marker.exists(), "the training state's pickle ran"
    message = str(err.value)
    assert isinstance(err.value, CheckpointError) and "not a readable training state" in message
    assert str(state_path(out)) in message and AFRESH in message and "\n" not in message
    assert main(_train_cli(synth_root, out)) == 1
    _one_line_error(capsys, str(state_path(out)), AFRESH)
    assert not marker.exists()


def _random_bytes(good: Path, spath: Path) -> None:
    spath.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())


def _truncated(good: Path, spath: Path) -> None:
    data = state_path(good).read_bytes()
    spath.write_bytes(data[: len(data) // 2])


def _empty(good: Path, spath: Path) -> None:
    spath.write_bytes(b"")


def _not_a_dict(good: Path, spath: Path) -> None:
    torch.save([torch.zeros(3), 1, "two"], spath)


def _missing_keys(good: Path, spath: Path) -> None:
    state = read_state(state_path(good))
    del state["optimizer"], state["torch_rng"]
    torch.save(state, spath)


def _wrong_type(good: Path, spath: Path) -> None:
    state = read_state(state_path(good))
    state["epoch"] = "1"
    torch.save(state, spath)


def _weights_do_not_fit(good: Path, spath: Path) -> None:
    state = read_state(state_path(good))
    state["model"] = {"head.weight": torch.zeros(1)}
    torch.save(state, spath)


def _bad_rng(good: Path, spath: Path) -> None:
    state = read_state(state_path(good))
    state["torch_rng"] = torch.zeros(3)
    torch.save(state, spath)


@pytest.mark.parametrize("damage, what", [
    (_random_bytes, "not a readable training state"), (_truncated, "not a readable training state"),
    (_empty, "not a readable training state"), (_not_a_dict, "holds a list, not a dict"),
    (_missing_keys, "no optimizer, torch_rng"), (_wrong_type, "'epoch' of the training state is a str, not an integer"),
    (_weights_do_not_fit, "the saved model does not fit this run"),
    (_bad_rng, "random generator state is unusable"),
], ids=["random-bytes", "truncated", "empty", "not-a-dict", "missing-keys", "wrong-type", "weights-do-not-fit",
        "bad-rng"])
def test_a_damaged_training_state_gives_one_line(damage, what, trained, synth_root, tmp_path, capsys):
    from avo_xai.cli.main import main

    settings, good = trained
    out = tmp_path / "m.pt"
    damage(good, state_path(out))
    with pytest.raises(CheckpointError) as err:
        train(settings, out, resume=True, progress=False)
    message = str(err.value)
    assert what in message and str(state_path(out)) in message and message.endswith(AFRESH)
    # the CLI's settings (its data label) differ from these, and settings are compared after the file is read
    if damage not in (_weights_do_not_fit, _bad_rng):
        assert main(_train_cli(synth_root, out)) == 1
        _one_line_error(capsys, str(state_path(out)), what, AFRESH)


def test_the_training_state_holds_only_weights_only_types(trained):
    settings, good = trained
    state = torch.load(state_path(good), map_location="cpu", weights_only=True)
    assert state["settings"] == settings.to_dict()
    assert json.loads(json.dumps(state["settings"])) == state["settings"]


def test_settings_are_plain_json_so_that_a_resumed_comparison_is_exact(synth_root, tmp_path):
    odd = _settings(Path(synth_root), train_seqs=["00"], lr=np.float64(1e-3), seed=np.int64(0), lr_decay=True,
                    config=CONFIGS["tiny"].with_input_size((np.int64(32), 104)), init=None)
    d = odd.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["data_root"] == str(synth_root) and type(d["seed"]) is int and d["config"]["input_size"] == [32, 104]
    assert d == _settings(synth_root, lr_decay=True).to_dict()  # the same run, spelt with plain values
    # a run whose settings came with a path and numpy scalars trains, saves and resumes
    out = tmp_path / "odd.pt"
    train(odd, out, progress=False)
    assert load_checkpoint(out).provenance["settings"]["data_root"] == str(synth_root)
    state = torch.load(state_path(out), weights_only=True)
    state["settings"]["epochs"] = 2
    torch.save(state, state_path(out))
    more = TrainSettings(**{**odd.__dict__, "epochs": 2})
    assert [h["epoch"] for h in train(more, out, resume=True, progress=False).history] == [1, 2]


def test_training_targets_without_a_positive_definite_covariance_stop_before_training(synth_root, tmp_path,
                                                                                      monkeypatch):
    monkeypatch.setattr(trainer, "target_statistics", lambda targets: (np.zeros(6), np.zeros((6, 6))))
    with pytest.raises(DataError, match=r"sequences 00 in .* cannot define the paper's loss.*not positive definite"):
        train(_settings(synth_root), tmp_path / "flat.pt", progress=False)
    assert not (tmp_path / "flat.pt").exists()


# --- checkpoints ---------------------------------------------------------------------------------


def _asymmetric(cov):
    cov = np.array(cov)
    cov[0, 1] += 1e-3 * np.abs(cov).max()
    return cov.tolist()


def _indefinite(cov):
    cov = np.array(cov)
    cov[2, 2] = -cov[2, 2]
    return cov.tolist()


def _nan_cov(cov):
    cov = np.array(cov)
    cov[1, 1] = np.nan
    return cov.tolist()


def _drop(key):
    return lambda p: p.pop(key)


def _put(key, value):
    return lambda p: p.__setitem__(key, value(p[key]) if callable(value) else value)


def _config_item(key, value):
    return lambda p: p["config"].__setitem__(key, value)


CHECKPOINT_DAMAGE = {
    "state_dict missing": (_drop("state_dict"), "'state_dict' (the weights) is missing"),
    "state_dict a list": (_put("state_dict", [1, 2]), "'state_dict' is a list, not a mapping of names to tensors"),
    "state_dict value": (lambda p: p["state_dict"].__setitem__("head.weight", "w"), "maps 'head.weight' to a str"),
    "config missing": (_drop("config"), "'config' (the model configuration) is missing"),
    "config a string": (_put("config", "tiny"), "'config' is a str, not a mapping"),
    "config unknown key": (_config_item("depth", 3), "'config' has unknown keys ['depth']"),
    "config width": (_config_item("width", "wide"), "'config' width is 'wide', not a positive number"),
    "config hidden": (_config_item("lstm_hidden", 32.5), "'config' lstm_hidden is 32.5, not a positive integer"),
    "config input size": (_config_item("input_size", [32]), "'config' input_size is [32], not two positive"),
    "config no name": (lambda p: p["config"].pop("name"), "'config' has no name"),
    "format version": (_put("format_version", "1"), "'format_version' is '1', not an integer"),
    "mean missing": (_drop("target_mean"), "'target_mean' is missing"),
    "mean short": (_put("target_mean", [0.0] * 5), "'target_mean' has shape (5,), not 6 numbers"),
    "mean nan": (_put("target_mean", [0.0] * 5 + [float("nan")]), "'target_mean' holds NaN"),
    "mean text": (_put("target_mean", "000000"), "'target_mean' is a str, not numbers"),
    "cov missing": (_drop("target_cov"), "'target_cov' is missing"),
    "cov 5x5": (_put("target_cov", np.eye(5).tolist()), "'target_cov' has shape (5, 5), not 6x6"),
    "cov nan": (_put("target_cov", _nan_cov), "'target_cov' is a covariance with NaN"),
    "cov asymmetric": (_put("target_cov", _asymmetric), "'target_cov' is a covariance that is not symmetric"),
    "cov indefinite": (_put("target_cov", _indefinite), "'target_cov' is a covariance that is not positive definite"),
    "cov zero": (_put("target_cov", np.zeros((6, 6)).tolist()), "not positive definite (smallest eigenvalue 0)"),
    "cov ragged": (_put("target_cov", [[1.0] * 6] * 5 + [[1.0]]), "'target_cov' does not hold numbers only"),
    "normalisation": (_put("normalisation", ["RGB"]), "'normalisation' is a list, not a mapping"),
    "provenance": (_put("provenance", "trained"), "'provenance' is a str, not a mapping"),
}


@pytest.mark.parametrize("case", list(CHECKPOINT_DAMAGE))
def test_a_malformed_checkpoint_field_gives_one_line(case, tiny_checkpoints, tmp_path, capsys):
    from avo_xai.cli.main import main

    damage, what = CHECKPOINT_DAMAGE[case]
    payload = torch.load(tiny_checkpoints["avo"], map_location="cpu", weights_only=True)
    damage(payload)
    bad = tmp_path / "bad.pt"
    torch.save(payload, bad)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(bad)
    message = str(err.value)
    assert message.startswith(f"{bad}: ") and what in message and "\n" not in message, message
    assert message.endswith("retrain with `avo-xai train` or use another checkpoint")
    assert main(["export", "--model", str(bad), "--out", str(tmp_path / "x.onnx")]) == 1
    _one_line_error(capsys, str(bad), what)
    assert not (tmp_path / "x.onnx").exists()


def test_well_formed_checkpoints_still_load(tiny_checkpoints, tmp_path):
    from avo_xai.models.vonet import zoo

    for spec in ("avo", "deepvo"):
        ckpt = load_checkpoint(zoo.resolve(spec))
        assert ckpt.target_cov.shape == (6, 6) and ckpt.config == CONFIGS["small"]
    payload = torch.load(tiny_checkpoints["deepvo"], map_location="cpu", weights_only=True)
    # files of earlier versions may lack the optional parts; the defaults fill them in
    for key in ("normalisation", "provenance"):
        payload.pop(key)
    payload["config"].pop("dropout")
    torch.save(payload, tmp_path / "old.pt")
    ckpt = load_checkpoint(tmp_path / "old.pt")
    assert ckpt.provenance == {} and ckpt.normalisation["offset"] == -0.5 and ckpt.config == CONFIGS["tiny"]
    ckpt.build_model()


def test_a_malicious_checkpoint_is_refused_without_running(tiny_checkpoints, tmp_path):
    marker = tmp_path / "ran"
    payload = torch.load(tiny_checkpoints["avo"], map_location="cpu", weights_only=True)
    payload["provenance"] = _payloads(marker)["os.system"]
    torch.save(payload, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_checkpoint(tmp_path / "evil.pt")
    assert not marker.exists()


# --- attribution frames --------------------------------------------------------------------------


def _frame() -> FrameAttribution:
    rng = np.random.default_rng(0)
    return FrameAttribution(frame=3, prev=rng.normal(size=(3, 4, 5)), cur=rng.normal(size=(3, 4, 5)), f_input=1.0,
                            f_baseline=0.25, delta=1e-3, steps=16)


def test_an_attribution_frame_with_an_object_array_is_refused_without_unpickling(tmp_path):
    marker = tmp_path / "ran"
    f = _frame()
    evil = np.empty(1, dtype=object)
    evil[0] = _WritesFile(marker)
    np.savez(tmp_path / "000003.npz", prev=evil, cur=f.cur, scale=np.float64(1.0), scalars=np.zeros(6))
    with pytest.raises(ResultError, match=r"000003.npz is not a readable attribution frame \(ValueError\)"):
        FrameAttribution.load(tmp_path / "000003.npz")
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["random bytes", "missing key", "short scalars", "bad index"])
def test_a_damaged_attribution_result_gives_one_line(damage, tmp_path):
    f = _frame()
    result = AttributionResult(model="m", arch="avo", checkpoint_sha256="0", seq="00", target="speed",
                               baseline="black", steps=16, input_size=(4, 5), frames=[f])
    folder = result.save(tmp_path / "r")
    assert np.allclose(AttributionResult.load(folder).frames[0].prev, f.prev, rtol=1e-2, atol=1e-3)
    npz = folder / "000003.npz"
    if damage == "random bytes":
        npz.write_bytes(b"PK\x03\x04" + bytes(100))
    elif damage == "missing key":
        np.savez(npz, prev=f.prev, cur=f.cur)
    elif damage == "short scalars":
        np.savez(npz, prev=f.prev, cur=f.cur, scale=np.float64(1.0), scalars=np.zeros(3))
    else:
        (folder / "attribution.json").write_text("[1, 2")
    with pytest.raises(ResultError) as err:
        AttributionResult.load(folder)
    assert "\n" not in str(err.value) and "rerun avo-xai saliency" in str(err.value)
    assert str(folder) in str(err.value)
