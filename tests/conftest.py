"""Shared fixtures. The real KITTI material the tests read lives in tests/data (see its README)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = Path(__file__).resolve().parent / "data"

# Built-in data and caches of the test session live apart from the user's cache; the folder
# persists between runs like a build cache (the generator version is part of its layout).
os.environ.setdefault("AVO_XAI_CACHE", str(Path(tempfile.gettempdir()) / "avo-xai-test-cache"))

try:  # one thread per test worker: pytest-xdist runs two workers on two cores
    import torch

    torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else max(1, os.cpu_count() or 1))
except ImportError:  # pragma: no cover
    pass


@pytest.fixture(scope="session")
def real_data() -> Path:
    """The repository's real-data folder (trimmed copies of the shared test data); never skipped."""
    if not (REAL_DATA / "kitti_mini").is_dir():
        pytest.fail(f"real test data not found at {REAL_DATA}; it is part of the repository")
    return REAL_DATA


@pytest.fixture(scope="session")
def kitti_mini(real_data: Path) -> Path:
    """A KITTI root with the first 16 real frames of sequence 06 (gray, 1226x370) and their poses."""
    return real_data / "kitti_mini"


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory) -> dict[str, Path]:
    """Untrained tiny AVO and DeepVO checkpoints (attention switched on) for fast pipeline tests."""
    from avo_xai.models import CONFIGS, VONet
    from avo_xai.models.vonet.checkpoint import save_checkpoint

    out = {}
    folder = tmp_path_factory.mktemp("ckpt")
    for k, arch in enumerate(("avo", "deepvo")):
        torch.manual_seed(10 + k)
        model = VONet(arch, CONFIGS["tiny"])
        model.set_target_statistics(torch.tensor([0.0, 0.0, 0.8, 0.0, 0.0, 0.0]), torch.tensor([0.05, 0.02, 0.4, 0.004, 0.02, 0.004]))
        with torch.no_grad():
            bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
            for bn in bns:  # exact BatchNorm statistics of random input, so outputs depend on it
                bn.reset_running_stats()
                bn.momentum = None
            model.train()
            for _ in range(4):
                model(torch.rand(2, 3, 6, *CONFIGS["tiny"].input_size) - 0.5)
            model.eval()
            for bn in bns:
                bn.momentum = 0.1
            model.head.weight.normal_(0, 0.2)
            if model.attention is not None:
                model.attention.gamma.fill_(0.5)
        cov = np.diag([0.05, 0.02, 0.4, 0.004, 0.02, 0.004]) ** 2
        path = folder / f"{arch}-tiny.pt"
        save_checkpoint(path, model, np.array([0, 0, 0.8, 0, 0, 0.0]), cov, {"data": "untrained test model"})
        out[arch] = path
    return out


@pytest.fixture
def computed(monkeypatch):
    """The frames whose attribution was computed (not taken from the cache), in call order."""
    from avo_xai.attribution.engine import SequenceExplainer

    calls: list[int] = []
    original = SequenceExplainer.attribute_frame

    def spy(self, prev, cur, state, frame, *args, **kwargs):
        calls.append(frame)
        return original(self, prev, cur, state, frame, *args, **kwargs)

    monkeypatch.setattr(SequenceExplainer, "attribute_frame", spy)
    return calls
