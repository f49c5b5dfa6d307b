"""A user's model is code (issue 22): its contract is checked once on a probe input, before any
work, and every breach is one line naming the problem and the fix; its cached results are keyed
by what it computes (the factory, the target covariance, a probe fingerprint), so another
factory, an edited imported module or a changed covariance file never gets stale maps."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest
import torch

from avo_xai.errors import CheckpointError
from avo_xai.models.contract import check_contract
from avo_xai.models.registry import display_name, load_model

from helpers import cli, one_error_line, write_module

BASE = '''
import numpy as np
import torch


class Net(torch.nn.Module):
    input_size = (32, 96)
    context = "none"

    def __init__(self, sign=1.0):
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(3.0))
        self.sign = sign

    def step(self, pair, state):
        a, b = pair[:, :3], pair[:, 3:]
        speed = self.sign * (self.w * ((b - a) ** 2).mean(dim=(1, 2, 3)) + 0.4)
        z = torch.zeros_like(speed)
        return torch.stack([z, z, speed, z, z, z], 1), None


def build():
    return Net()


def build_neg():
    return Net(-1.0)
'''


_write, _run = write_module, cli


def _one_error_line(capsys) -> str:
    return one_error_line(capsys.readouterr().err)


# ----------------------------------------------------------------------------- cache keys


def test_another_factory_of_the_same_file_is_another_model(tmp_path, kitti_mini, capsys, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    path = _write(tmp_path, "net.py", BASE)
    _, plain = load_model(f"python:{path}")
    _, negated = load_model(f"python:{path}:build_neg")
    assert plain.sha256 != negated.sha256
    assert display_name(f"python:{path}:build_neg", negated) == "python:net:build_neg"
    fx = {}
    for spec in (f"python:{path}", f"python:{path}:build_neg"):
        out = tmp_path / f"out-{len(fx)}"
        assert _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models", spec,
                    "--target", "tz", "--steps", "4", "--out", out) == 0, capsys.readouterr().err
        import pandas as pd

        fx[spec] = pd.read_csv(out / "completeness.csv")["F(x)"].to_numpy()
    a, b = fx.values()
    assert np.all(a > 0) and np.allclose(b, -a, rtol=1e-5)  # the negated model's own maps, not cached ones


def test_an_edited_imported_module_changes_the_key(tmp_path):
    _write(tmp_path, "helper_scale.py", "SCALE = 3.0\n")
    body = BASE.replace("import torch\n", "import sys, os\nsys.path.insert(0, os.path.dirname(__file__))\n"
                        "import torch\nimport helper_scale\n", 1).replace(
        "torch.tensor(3.0)", "torch.tensor(helper_scale.SCALE)")
    path = _write(tmp_path, "uses_helper.py", body)
    try:
        _, first = load_model(f"python:{path}")
        _write(tmp_path, "helper_scale.py", "SCALE = 5.0\n")
        sys.modules.pop("helper_scale", None)  # a new run imports the edited module
        _, second = load_model(f"python:{path}")
    finally:
        sys.modules.pop("helper_scale", None)
    assert first.sha256 != second.sha256
    assert first.provenance["probe_fingerprint"] != second.provenance["probe_fingerprint"]


def test_a_changed_covariance_file_changes_the_key_and_the_loss(tmp_path, kitti_mini, capsys, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    cov_file = tmp_path / "cov.txt"
    np.savetxt(cov_file, np.diag([0.01, 0.01, 0.2, 1e-4, 1e-3, 1e-4]))
    body = BASE.replace("    def __init__(self, sign=1.0):\n        super().__init__()\n",
                        "    def __init__(self, sign=1.0):\n        super().__init__()\n"
                        f"        self.target_cov = np.loadtxt({str(cov_file)!r})\n")
    path = _write(tmp_path, "withcov.py", body)
    values = []
    for scale in (1.0, 4.0):
        np.savetxt(cov_file, scale * np.diag([0.01, 0.01, 0.2, 1e-4, 1e-3, 1e-4]))
        out = tmp_path / f"loss-{scale}"
        assert _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
                    f"python:{path}", "--target", "loss", "--steps", "4", "--out", out) == 0, capsys.readouterr().err
        import pandas as pd

        values.append(pd.read_csv(out / "completeness.csv")["F(x)"].to_numpy())
    np.testing.assert_allclose(values[1], values[0] / 4.0, rtol=1e-4)  # recomputed with the new Sigma


# ----------------------------------------------------------------------------- the contract

BAD_MODULES = {
    "bfloat16 weights": ("return Net().to(torch.bfloat16)", "is bfloat16"),
    "float64 weights": ("return Net().double()", "is float64"),
    "meta weights": ("return Net().to('meta')", "meta device"),
    "detaching step": ("n = Net(); f = n.step; n.step = lambda p, s: (f(p, s)[0].detach(), None); return n",
                       "does not depend on the input pair differentiably"),
    "no_grad step": ("n = Net(); f = n.step; n.step = lambda p, s: _nograd(f, p, s); return n",
                     "does not depend on the input pair differentiably"),
    # a module that ignores its input is analysed with a warning (tests/test_reliability_contract.py)
    "input_size 0": ("n = Net(); n.input_size = (0, 96); return n", "input_size 0x96 is outside"),
    "input_size negative": ("n = Net(); n.input_size = (-32, 96); return n", "input_size -32x96 is outside"),
    "input_size 120 GB": ("n = Net(); n.input_size = (100000, 100000); return n", "is outside what avo-xai"),
    "input_size of text": ("n = Net(); n.input_size = ('a', 'b'); return n", "not two integers"),
    "one value": ("n = Net(); f = n.step; n.step = lambda p, s: f(p, s)[0]; return n", "returned a Tensor"),
    "three values": ("n = Net(); f = n.step; n.step = lambda p, s: (*f(p, s), 1); return n", "returned 3 values"),
    "xi (6,)": ("n = Net(); f = n.step; n.step = lambda p, s: (f(p, s)[0][0], None); return n", "of shape (6,)"),
    "xi (B, 6, 1)": ("n = Net(); f = n.step; n.step = lambda p, s: (f(p, s)[0][..., None], None); return n",
                     "of shape (1, 6, 1)"),
    "xi int": ("n = Net(); f = n.step; n.step = lambda p, s: (f(p, s)[0].long(), None); return n", "of dtype int64"),
    "xi numpy": ("n = Net(); f = n.step; n.step = lambda p, s: (f(p, s)[0].detach().numpy(), None); return n",
                 "a ndarray, not a torch tensor"),
    "xi NaN": ("n = Net(); f = n.step; n.step = lambda p, s: (f(p, s)[0] * float('nan'), None); return n",
               "not finite"),
    "target_cov text": ("n = Net(); n.target_cov = 'diag'; return n", "target_cov is a str"),
    "target_cov 3x3": ("n = Net(); n.target_cov = np.eye(3); return n", "target_cov has shape (3, 3)"),
    "target_cov -I": ("n = Net(); n.target_cov = -np.eye(6); return n", "not positive definite"),
    "batch rows interact": ("n = Net(); f = n.step; n.step = lambda p, s: (f(p, s)[0] + f(p, s)[0].mean(0), None); "
                            "return n", "batch rows must not interact"),
}

STATEFUL = '''

class Rec(Net):
    context = "sequence"

    def initial_state(self, batch, like):
        return torch.zeros(batch, 4, device=like.device)

    def step(self, pair, state):
        xi, _ = super().step(pair, None)
        return xi, STATE


def build_bad():
    return Rec()
'''

BAD_STATES = {
    "state changes shape": ("torch.cat([state, state], 1)", "changed shape in one step"),
    "int state": ("state.long()", "not floating point"),
    "dict state": ("{'h': state}", "a dict"),
    "state without batch": ("state[0]", "the batch must be its first dimension"),
}


def _bad_module(tmp_path, factory_body: str) -> str:
    body = BASE + textwrap.dedent('''

    def _nograd(f, p, s):
        with torch.no_grad():
            return f(p, s)


    def build_bad():
    ''') + f"    {factory_body}\n"
    return f"python:{_write(tmp_path, 'bad.py', body)}:build_bad"


@pytest.mark.parametrize("case", sorted(BAD_MODULES))
def test_a_module_that_breaks_the_contract_is_one_line(case, tmp_path, kitti_mini, capsys):
    body, words = BAD_MODULES[case]
    spec = _bad_module(tmp_path, body)
    out = tmp_path / "out"
    rc = _run("loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models", spec, "--out", out)
    line = _one_error_line(capsys)
    assert rc == 1 and words in line, line
    assert not out.exists()


@pytest.mark.parametrize("case", sorted(BAD_STATES))
def test_a_state_that_breaks_the_contract_is_one_line(case, tmp_path, kitti_mini, capsys):
    expr, words = BAD_STATES[case]
    body = BASE + STATEFUL.replace("STATE", expr)
    spec = f"python:{_write(tmp_path, 'badstate.py', body)}:build_bad"
    rc = _run("loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models", spec,
              "--out", tmp_path / "out")
    line = _one_error_line(capsys)
    assert rc == 1 and words in line, line


def test_a_good_stateful_module_passes_and_has_a_fingerprint(tmp_path):
    body = BASE + STATEFUL.replace("STATE", "state + 1")
    model, card = load_model(f"python:{_write(tmp_path, 'goodstate.py', body)}:build_bad")
    report = check_contract(model, "goodstate")
    assert report.stateful and len(report.fingerprint) == 64
    assert card.provenance["probe_fingerprint"] == report.fingerprint


@pytest.mark.parametrize("where", ["module", "factory"])
def test_sys_exit_zero_in_a_model_file_is_a_failure(where, tmp_path, kitti_mini, capsys):
    body = (BASE + "\nimport sys\nsys.exit(0)\n") if where == "module" else BASE.replace(
        "def build():\n    return Net()", "def build():\n    import sys\n    sys.exit(0)")
    spec = f"python:{_write(tmp_path, 'exits.py', body)}"
    out = tmp_path / "out"
    rc = _run("loss", "--seq", "06", "--frames", "3:6", "--kitti-root", kitti_mini, "--models", spec, "--out", out)
    line = _one_error_line(capsys)
    assert rc == 1 and "sys.exit(0)" in line
    assert not out.exists()


def test_a_trajectory_of_the_wrong_shape_or_nan_names_the_model(tmp_path, kitti_mini, capsys):
    for body, words in (("return [np.eye(4)] * 2 + [np.eye(3)]", "trajectory(xi, natives, start) failed"),
                        ("return np.full((len(xi) + 1, 4, 4), np.nan)", "not finite"),
                        ("return np.stack([np.eye(4)] * len(xi))", "not (")):
        source = BASE.replace("        return torch.stack([z, z, speed, z, z, z], 1), None\n",
                              "        return torch.stack([z, z, speed, z, z, z], 1), None\n\n"
                              "    def trajectory(self, xi, natives, start):\n"
                              f"        {body}\n")
        spec = f"python:{_write(tmp_path, 'traj.py', source)}"
        rc = _run("evaluate", "--seq", "06", "--kitti-root", kitti_mini, "--models", spec, "--out", tmp_path / "ev")
        line = _one_error_line(capsys)
        assert rc == 1 and "traj.py:build" in line and words in line, line
        assert not (tmp_path / "ev").exists()


def test_a_model_file_name_of_250_characters_runs(tmp_path, kitti_mini, capsys, monkeypatch):
    monkeypatch.setenv("AVO_XAI_CACHE", str(tmp_path / "cache"))
    path = _write(tmp_path, "m" * 247 + ".py", BASE)
    out = tmp_path / "out"
    assert _run("saliency", "--seq", "06", "--frames", "3:5", "--kitti-root", kitti_mini, "--models",
                f"python:{path}", "--steps", "4", "--out", out) == 0, capsys.readouterr().err
    (folder,) = [p for p in out.iterdir() if p.is_dir() and p.name.startswith("python:")]
    assert len(folder.name) <= 80 and (folder / "000004.npz").is_file()


def test_contract_refuses_a_module_in_the_library_api_too():
    class Broken(torch.nn.Module):
        input_size = (32, 96)
        context = None

        def step(self, pair, state):
            return pair.mean(dim=(1, 2, 3))

    from avo_xai.models.protocol import ModuleAdapter

    broken = Broken()
    broken.context = "none"
    with pytest.raises(CheckpointError, match="returned a Tensor"):
        check_contract(ModuleAdapter(broken, "broken"), "broken")
