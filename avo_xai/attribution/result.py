"""Attribution results: per frame, w.r.t. both frames of the pair, with completeness; saved as
compressed NPZ (one file per frame) plus a JSON index, and reloaded without recomputing."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from avo_xai.errors import ResultError

INDEX = "attribution.json"


@dataclass
class FrameAttribution:
    """IG of one frame t: the pair (t-1, t) with the recurrent state before t held fixed."""

    frame: int
    prev: np.ndarray  # (3, H, W) attribution w.r.t. frame t-1 (network input space)
    cur: np.ndarray  # (3, H, W) w.r.t. frame t
    f_input: float  # F(x)
    f_baseline: float  # F(baseline)
    delta: float  # sum(attr) - (F(x) - F(baseline)), the convergence delta
    steps: int
    seconds: float = 0.0
    quadrature_error: float = float("nan")  # rel. L2 of the n- against the n/2-step result, where
    # --tolerance asked for it (NaN: not estimated)
    gradient_evaluations: int = 0  # forward+backward passes of the pair, every round included (0: not counted)
    cached: bool = field(default=False, compare=False)  # read from the attribution cache (not saved)

    @property
    def completeness(self) -> float:
        """|sum(attr) - (F(x) - F(b))| / |F(x) - F(b)| (0 is exact; NaN for methods without the
        completeness property)."""
        return abs(self.delta) / max(abs(self.f_input - self.f_baseline), 1e-30)

    @property
    def covered_share(self) -> float:
        """(F(x) - F(baseline)) / F(x): the share of the output that the attribution explains
        (the rest is what the baseline pair already gives, mostly the recurrent state's part)."""
        return (self.f_input - self.f_baseline) / self.f_input if self.f_input != 0 else float("nan")

    def saliency(self, which: str = "combined") -> np.ndarray:
        """(H, W) magnitude map: sum over colour channels of |attribution|; ``signed``: the sum
        over channels and both frames with signs kept (evidence for more or for less output)."""
        if which == "signed":
            return self.prev.sum(0) + self.cur.sum(0)
        if which == "prev":
            return np.abs(self.prev).sum(0)
        if which == "cur":
            return np.abs(self.cur).sum(0)
        if which == "combined":
            return np.abs(self.prev).sum(0) + np.abs(self.cur).sum(0)
        raise ValueError(f"which must be prev, cur, combined or signed, not {which!r}")

    def save(self, path: Path) -> None:
        # float16 relative to the frame's largest value keeps 3 digits without underflow
        scale = float(max(np.abs(self.prev).max(), np.abs(self.cur).max(), 1e-30))
        np.savez_compressed(path, prev=(self.prev / scale).astype(np.float16),
                            cur=(self.cur / scale).astype(np.float16), scale=np.float64(scale),
                            scalars=np.array([self.frame, self.f_input, self.f_baseline, self.delta,
                                              self.steps, self.seconds, self.quadrature_error,
                                              self.gradient_evaluations], np.float64))

    @classmethod
    def load(cls, path: Path) -> FrameAttribution:
        """Read a frame written by :meth:`save`; a damaged or foreign file is a :class:`ResultError`."""
        try:
            # never unpickle: an object array in a result file is refused, not executed
            with np.load(path, allow_pickle=False) as z:
                s = np.asarray(z["scalars"], dtype=np.float64)
                scale = float(z["scale"])
                prev, cur = z["prev"].astype(np.float32) * scale, z["cur"].astype(np.float32) * scale
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as err:
            raise ResultError(f"{path} is not a readable attribution frame ({type(err).__name__}); delete it "
                              "and rerun avo-xai saliency") from None
        if s.shape not in ((6,), (7,), (8,)) or prev.shape != cur.shape or prev.ndim != 3:
            raise ResultError(f"{path} is not an attribution frame of avo-xai (scalars {s.shape}, maps "
                              f"{prev.shape} and {cur.shape}); delete it and rerun avo-xai saliency")
        return cls(frame=int(s[0]), prev=prev, cur=cur, f_input=float(s[1]), f_baseline=float(s[2]),
                   delta=float(s[3]), steps=int(s[4]), seconds=float(s[5]),
                   quadrature_error=float(s[6]) if len(s) > 6 else float("nan"),
                   gradient_evaluations=int(s[7]) if len(s) > 7 and np.isfinite(s[7]) else 0)


class StoredFrames(Sequence):
    """The frames of a result in a folder (``<frame:06d>.npz``), read one at a time on access:
    a long run holds one frame's maps, not all of them."""

    def __init__(self, folder: str | Path, indices: list[int]) -> None:
        self.folder = Path(folder)
        self.indices = [int(t) for t in indices]
        self._pos = {t: k for k, t in enumerate(self.indices)}

    def path(self, frame: int) -> Path:
        return self.folder / f"{frame:06d}.npz"

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        return FrameAttribution.load(self.path(self.indices[k]))

    def __iter__(self) -> Iterator[FrameAttribution]:
        for t in self.indices:
            yield FrameAttribution.load(self.path(t))

    def get(self, frame: int) -> FrameAttribution:
        if frame not in self._pos:
            raise KeyError(frame)
        return FrameAttribution.load(self.path(frame))

    def __repr__(self) -> str:
        return f"StoredFrames({self.folder}, {len(self)} frames)"


@dataclass
class AttributionResult:
    """Integrated gradients of one model over a frame range."""

    model: str
    arch: str
    checkpoint_sha256: str
    seq: str
    target: str
    baseline: str
    steps: int
    input_size: tuple[int, int]
    frames: list[FrameAttribution] = field(default_factory=list)
    context_seconds: float = 0.0
    seconds: float = 0.0
    data: str = ""
    method: str = "ig"
    signed: bool = True  # whether the maps' signs carry meaning (evidence for more or less output)
    extras: dict = field(default_factory=dict)  # what a method reports beside its maps (AVO's gamma)

    def __len__(self) -> int:
        return len(self.frames)

    def frame(self, t: int) -> FrameAttribution:
        if isinstance(self.frames, StoredFrames):
            return self.frames.get(t)
        for f in self.frames:
            if f.frame == t:
                return f
        raise KeyError(t)

    def completeness_table(self) -> pd.DataFrame:
        return pd.DataFrame([{"model": self.model, "method": self.method, "frame": f.frame, "F(x)": f.f_input,
                              "F(baseline)": f.f_baseline, "sum(attr)": f.f_input - f.f_baseline + f.delta,
                              "covered_share": f.covered_share, "completeness": f.completeness,
                              "quadrature_error": f.quadrature_error, "steps": f.steps,
                              "gradient_evaluations": f.gradient_evaluations, "seconds": f.seconds}
                             for f in self.frames])

    def saliency_stack(self, which: str = "combined") -> np.ndarray:
        return np.stack([f.saliency(which) for f in self.frames])

    def meta(self) -> dict:
        d = {f: getattr(self, f) for f in self.__dataclass_fields__ if f != "frames"}
        d["extras"] = dict(self.extras)
        d["input_size"] = list(self.input_size)
        d["frame_indices"] = self.frame_indices
        return d

    @property
    def frame_indices(self) -> list[int]:
        if isinstance(self.frames, StoredFrames):
            return list(self.frames.indices)
        return [f.frame for f in self.frames]

    def save(self, folder: str | Path) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        if isinstance(self.frames, StoredFrames):  # the files as they are, one at a time
            import shutil

            for t in self.frames.indices:
                if self.frames.path(t).resolve() != (folder / f"{t:06d}.npz").resolve():
                    shutil.copyfile(self.frames.path(t), folder / f"{t:06d}.npz")
        else:
            for f in self.frames:
                f.save(folder / f"{f.frame:06d}.npz")
        (folder / INDEX).write_text(json.dumps(self.meta(), indent=1))
        return folder

    @classmethod
    def load(cls, folder: str | Path, lazy: bool = False) -> AttributionResult:
        """The result saved in ``folder``; ``lazy``: frames read from disk when used."""
        folder = Path(folder)
        index = folder / INDEX
        if not index.is_file():
            raise ResultError(f"{folder} holds no attribution result ({INDEX} missing); run avo-xai saliency")
        try:
            meta = json.loads(index.read_text())
            indices = [int(t) for t in meta.pop("frame_indices")]
            meta["input_size"] = tuple(meta["input_size"])
        except (ValueError, KeyError, TypeError, AttributeError, RecursionError) as err:
            raise ResultError(f"{index} is not an attribution index ({type(err).__name__}); rerun "
                              "avo-xai saliency") from None
        if lazy:
            missing = [t for t in indices if not (folder / f"{t:06d}.npz").is_file()]
            if missing:
                raise ResultError(f"{folder / f'{missing[0]:06d}.npz'} is missing; rerun avo-xai saliency")
            frames = StoredFrames(folder, indices)
        else:
            frames = [FrameAttribution.load(folder / f"{t:06d}.npz") for t in indices]
        try:
            return cls(frames=frames, **meta)
        except TypeError:
            raise ResultError(f"{index} has fields that are not those of an attribution result; rerun "
                              "avo-xai saliency") from None

    def _repr_html_(self) -> str:
        c = np.array([f.completeness for f in self.frames]) if self.frames else np.zeros(1)
        return (f"<b>AttributionResult</b> {self.model} ({self.arch}, {self.method}) sequence {self.seq}, "
                f"{len(self.frames)} frames, target <code>{self.target}</code>, baseline "
                f"<code>{self.baseline}</code>, {self.steps} steps; completeness median {np.median(c):.3g}, "
                f"max {c.max():.3g}; {self.seconds:.1f} s")
