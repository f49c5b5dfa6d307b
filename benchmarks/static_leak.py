"""Where a static pair's motion comes from: a checkpoint's translation for frame t twice, from the
initial state, under changes of the frame that keep the pair static (gray, blur, noise, exposure,
flips, a shift of 8 rows), on real KITTI frames and on built-in frames side by side. A leak that
a shift removes follows the layout of the scene; one that blur removes, its fine texture.

    python benchmarks/static_leak.py CHECKPOINT [--kitti-root ../shared/data/kitti_mini]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from avo_xai.data.builtin import ensure_builtin
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.models.protocol import VOModel
from avo_xai.models.registry import load_model

REPO = Path(__file__).resolve().parents[1]


def frames_of(model: VOModel, root: Path, seq: str, frames: list[int]) -> list[torch.Tensor]:
    s = KittiOdometry(root).sequence(seq)
    stack = FrameStack.load(s, range(min(frames), max(frames) + 1), model.input_size, progress=False)
    return [stack.images(stack.frames.index(f), stack.frames.index(f) + 1)[0] for f in frames]


def static_translation(model: VOModel, image: torch.Tensor) -> float:
    """Translation norm (m) of the step for (image, image) from the initial state."""
    x = model.preprocess(image[None])
    native, _ = model.step(torch.cat([x, x], 1), model.initial_state(1, x))
    return float(model.to_xi(native, None)[0, :3].norm())


def _blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    a = cv2.GaussianBlur(image.permute(1, 2, 0).numpy(), (0, 0), sigma)
    return torch.from_numpy(a).permute(2, 0, 1)


def _noise(image: torch.Tensor, std: float) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return (image + std * torch.randn(image.shape, generator=g)).clamp(0, 1)


def _gray(image: torch.Tensor) -> torch.Tensor:
    return (image * torch.tensor([0.299, 0.587, 0.114]).view(3, 1, 1)).sum(0, keepdim=True).expand_as(image)


VIEWS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "as recorded": lambda x: x, "gray": _gray, "blur 1 px": lambda x: _blur(x, 1.0),
    "blur 2 px": lambda x: _blur(x, 2.0), "noise 0.05": lambda x: _noise(x, 0.05),
    "half exposure": lambda x: x * 0.5, "low contrast": lambda x: 0.5 + (x - 0.5) * 0.4,
    "mirrored": lambda x: x.flip(-1), "upside down": lambda x: x.flip(-2),
    "shifted 8 rows": lambda x: torch.roll(x, 8, -2),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--kitti-root", type=Path, default=REPO.parent / "shared" / "data" / "kitti_mini",
                    help="a KITTI root with sequence 06 (tests/data/kitti_mini has frames 0-15)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model, _ = load_model(args.checkpoint)
    have = len(list((args.kitti_root / "sequences" / "06" / "image_0").glob("*.png")))
    kitti = frames_of(model, args.kitti_root, "06", [10, 20, 30, 40] if have > 40 else [5, 10, 15])
    builtin = frames_of(model, ensure_builtin(["07"], progress=False), "07", [100, 110, 120, 130])
    print(f"static pair from the initial state, m a frame ({args.checkpoint})")
    print(f"{'view':>16}  {'KITTI 06':>8}  {'built-in 07':>11}")
    with torch.no_grad():
        for name, view in VIEWS.items():
            k = np.mean([static_translation(model, view(i)) for i in kitti])
            b = np.mean([static_translation(model, view(i)) for i in builtin])
            print(f"{name:>16}  {k:8.3f}  {b:11.3f}")


if __name__ == "__main__":
    main()
