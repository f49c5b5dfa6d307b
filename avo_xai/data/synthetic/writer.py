"""Writes synthetic sequences in KITTI odometry layout, rendering frames in worker processes."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from avo_xai._progress import tqdm
from avo_xai.data.poses import write_pose_file
from avo_xai.data.synthetic.sequence import FRAME_RATE, SequenceSpec, SyntheticSequence

# bumped whenever the frames or the files beside them change (5: the 16-bit instance masks),
# so that a cache rendered by older code is rendered again rather than read
GENERATOR_VERSION = "5"
PNG = [cv2.IMWRITE_PNG_COMPRESSION, 6]
_CHUNK = 12  # frames per worker task


@dataclass
class SequenceSummary:
    """What a generated sequence holds; written as ``sequences/NN/synthetic.json``.

    ``seconds`` (the wall-clock time of the render) is for the caller to print: it is not
    written, so that the same spec gives byte-identical files (0.0 in a summary read back)."""

    seq: str
    n_frames: int
    height: int
    width: int
    seed: int
    path_length_m: float
    stopped_frames: int
    saturated_frames: int
    frames_with_moving_objects: int
    mean_moving_area: float
    max_moving_area: float
    seconds: float = 0.0
    generator_version: str = GENERATOR_VERSION

    @property
    def frames_per_second(self) -> float:
        """Render speed; NaN for a summary read back from disk (its time is not stored)."""
        return self.n_frames / self.seconds if self.seconds > 0 else float("nan")


#: SequenceSummary fields kept out of synthetic.json (they are not a property of the data)
_NOT_WRITTEN = ("seconds",)

_WORKER_CACHE: dict[SequenceSpec, SyntheticSequence] = {}


def _render_chunk(spec: SequenceSpec, frames: list[int], out_dir: str) -> list[float]:
    """Render and write frames; returns the moving-object area fraction of each frame."""
    seq = _WORKER_CACHE.get(spec)
    if seq is None:
        _WORKER_CACHE.clear()
        seq = _WORKER_CACHE[spec] = SyntheticSequence(spec)
    out = Path(out_dir)
    areas = []
    for f in frames:
        fr = seq.render(f)
        name = f"{f:06d}.png"
        cv2.imwrite(str(out / "image_2" / name), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR), PNG)
        cv2.imwrite(str(out / "semantic" / name), fr.semantic, PNG)
        cv2.imwrite(str(out / "dynamic" / name), fr.dynamic, PNG)
        cv2.imwrite(str(out / "instances" / name), instance_image(fr.object_id), PNG)
        areas.append(float((fr.dynamic > 0).mean()))
    return areas


def instance_image(object_id: np.ndarray) -> np.ndarray:
    """A frame's object ids as a 16-bit image (``instances/NNNNNN.png``: 0 on ground and sky)."""
    if object_id.size and int(object_id.max()) > np.iinfo(np.uint16).max:
        raise ValueError(f"object id {int(object_id.max())} does not fit a 16-bit instance mask")
    return object_id.astype(np.uint16)


def _write_calib(path: Path, rows: dict[str, np.ndarray]) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.writelines(f"{name}: " + " ".join(f"{v:.12e}" for v in m.ravel()) + "\n" for name, m in rows.items())


def write_sequence(spec: SequenceSpec, root: str | os.PathLike, workers: int | None = None,
                   progress: bool = True) -> SequenceSummary:
    """Render ``spec`` into ``root`` (KITTI layout). The sequence folder appears only when
    complete, and its poses file after it, so an interrupted run leaves nothing half-written."""
    root = Path(root)
    t0 = time.perf_counter()
    seq = SyntheticSequence(spec)
    final = root / "sequences" / spec.seq
    tmp = root / "sequences" / f".{spec.seq}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    for sub in ("image_2", "semantic", "dynamic", "instances"):
        (tmp / sub).mkdir(parents=True)
    workers = workers or min(2, os.cpu_count() or 1)
    chunks = [list(range(a, min(a + _CHUNK, spec.n_frames))) for a in range(0, spec.n_frames, _CHUNK)]
    areas = np.zeros(spec.n_frames)
    bar = tqdm(total=spec.n_frames, desc=f"synth {spec.seq}", unit="frame", disable=not progress,
               leave=False)
    try:
        if workers > 1:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = [(c, pool.submit(_render_chunk, spec, c, str(tmp))) for c in chunks]
                for c, fut in futures:
                    areas[c] = fut.result()
                    bar.update(len(c))
        else:
            for c in chunks:
                areas[c] = _render_chunk(spec, c, str(tmp))
                bar.update(len(c))
        bar.close()
        _write_calib(tmp / "calib.txt", seq.calib_rows())
        with open(tmp / "times.txt", "w", encoding="utf-8") as fh:
            fh.writelines(f"{t / FRAME_RATE:.6e}\n" for t in range(spec.n_frames))
        summary = SequenceSummary(
            seq=spec.seq, n_frames=spec.n_frames, height=spec.height, width=spec.width,
            seed=spec.seed, path_length_m=round(seq.path_length, 3),
            stopped_frames=int(seq.ego.stopped.sum()), saturated_frames=int(seq.saturated.sum()),
            frames_with_moving_objects=int((areas > 0).sum()),
            mean_moving_area=round(float(areas.mean()), 5), max_moving_area=round(float(areas.max()), 5),
            seconds=round(time.perf_counter() - t0, 2))
        # no timings in the data: they differ from run to run (see SequenceSummary)
        info = {k: v for k, v in asdict(summary).items() if k not in _NOT_WRITTEN}
        info |= {"spec": asdict(spec), "frame_rate_hz": FRAME_RATE}
        (tmp / "synthetic.json").write_text(json.dumps(info, indent=2))
        (root / "poses").mkdir(parents=True, exist_ok=True)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        write_pose_file(root / "poses" / f"{spec.seq}.txt", seq.poses)
    except BaseException:
        bar.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def read_summary(root: str | os.PathLike, seq: str) -> SequenceSummary | None:
    """The summary of a complete generated sequence, or None if it is missing or partial."""
    root = Path(root)
    info = root / "sequences" / seq / "synthetic.json"
    if not info.is_file() or not (root / "poses" / f"{seq}.txt").is_file():
        return None
    data = json.loads(info.read_text())
    fields = SequenceSummary.__dataclass_fields__
    return SequenceSummary(**{k: v for k, v in data.items() if k in fields})
