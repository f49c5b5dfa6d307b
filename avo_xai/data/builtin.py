"""The built-in data set: synthetic sequences in KITTI layout, generated on first use and cached.

Every command uses it when no KITTI root is given. It mirrors KITTI's split (sequences 00, 01,
02, 08, 09 for training; 03-07 and 10 for testing) and lives in the platform's cache folder, or
under ``$AVO_XAI_CACHE`` when that is set. Sequences are rendered on demand: a command that
needs sequence 07 renders 07 only.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

import platformdirs

from avo_xai._fs import exclusive_lock
from avo_xai.data.synthetic import SequenceSpec, read_summary, write_sequence
from avo_xai.data.synthetic.writer import GENERATOR_VERSION, SequenceSummary
from avo_xai.errors import DataError

CACHE_ENV = "AVO_XAI_CACHE"
BUILTIN_SEED = 2026
BUILTIN_SIZE = (128, 416)  # H, W: KITTI's aspect ratio at a third of its resolution
MAX_TRAFFIC = 5.0  # a denser world is mostly traffic jam
TRAIN_SEQUENCES = ("00", "01", "02", "08", "09")
TEST_SEQUENCES = ("03", "04", "05", "06", "07", "10")
BUILTIN_FRAMES = {
    "00": 800, "01": 400, "02": 800, "03": 500, "04": 300, "05": 700,
    "06": 500, "07": 1000, "08": 800, "09": 600, "10": 700,
}


def cache_dir() -> Path:
    """Root of everything avo-xai caches (built-in data, attributions)."""
    env = os.environ.get(CACHE_ENV)
    root = Path(env).expanduser() if env else Path(platformdirs.user_cache_dir("avo-xai"))
    if root.exists() and not root.is_dir():
        where = f"${CACHE_ENV}={env}" if env else str(root)
        raise DataError(f"the avo-xai cache folder {where} is a file, not a folder; move the file or set "
                        f"${CACHE_ENV} to a folder")
    return root


def builtin_dir(seed: int = BUILTIN_SEED, traffic: float = 1.0) -> Path:
    """KITTI root of the built-in set; other seeds are other worlds of the same generator, and
    ``traffic`` scales how much moving traffic they hold (extra training data, see ``avo-xai
    train --extra-seeds``)."""
    h, w = BUILTIN_SIZE
    dense = "" if traffic == 1.0 else f"-traffic{traffic:g}"
    return cache_dir() / "builtin" / f"v{GENERATOR_VERSION}-seed{seed}{dense}-{h}x{w}"


def builtin_spec(seq: str, seed: int = BUILTIN_SEED, traffic: float = 1.0) -> SequenceSpec:
    seq = f"{int(seq):02d}"
    if seq not in BUILTIN_FRAMES:
        known = ", ".join(sorted(BUILTIN_FRAMES))
        raise DataError(f"the built-in data has no sequence {seq} (it has {known}); "
                        "give --kitti-root for KITTI sequences 11-21")
    h, w = BUILTIN_SIZE
    if not 0.0 <= traffic <= MAX_TRAFFIC:
        raise DataError(f"traffic density {traffic:g}: give a multiplier between 0 and {MAX_TRAFFIC:g} (1: as in "
                        "the built-in set)")
    return SequenceSpec(seq=seq, n_frames=BUILTIN_FRAMES[seq], height=h, width=w, seed=seed, traffic=traffic)


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    """One generator at a time per cache folder (parallel test workers, two shells)."""
    try:
        root.mkdir(parents=True, exist_ok=True)
        fh = open(root / ".lock", "w")
    except OSError as err:
        raise DataError(f"cannot render the built-in data into {root} ({err.strerror or type(err).__name__}: "
                        f"{err.filename or root}); set ${CACHE_ENV} to a writable folder") from None
    with fh, exclusive_lock(fh):
        yield


def ensure_builtin(sequences: Iterable[str] | None = None, progress: bool = True,
                   seed: int = BUILTIN_SEED, traffic: float = 1.0) -> Path:
    """Render whatever of the requested built-in sequences is missing; return the KITTI root."""
    wanted = [builtin_spec(s, seed, traffic) for s in (sequences if sequences is not None else BUILTIN_FRAMES)]
    root = builtin_dir(seed, traffic)
    missing = [s for s in wanted if not _complete(root, s)]
    if missing:
        if getattr(multiprocessing.current_process(), "_inheriting", False):
            # a render worker importing a script that renders at import: it would wait forever on
            # the lock its parent holds
            raise DataError("the built-in data is being rendered from a worker process that is importing "
                            "the main script; put the script's work under `if __name__ == \"__main__\":`")
        with _locked(root):
            for spec in missing:
                if not _complete(root, spec):
                    if progress:
                        print(f"avo-xai: rendering built-in sequence {spec.seq} "
                              f"({spec.n_frames} frames) into {root}")
                    write_sequence(spec, root, progress=progress)
    return root


def _complete(root: Path, spec: SequenceSpec) -> bool:
    summary = read_summary(root, spec.seq)
    return summary is not None and summary.n_frames == spec.n_frames and summary.seed == spec.seed


def builtin_summaries() -> dict[str, SequenceSummary | None]:
    root = builtin_dir()
    return {seq: read_summary(root, seq) for seq in BUILTIN_FRAMES}
