"""Shards: the unit of attribution work, (model, sequence, frame range), run in this process or
on a cluster (:mod:`avo_xai.cluster`) with the same arithmetic.

A shard needs the recurrent state before its first frame. For the project's networks one
forward-only pass over the sequence (:func:`plan_context`) finds the state at every shard's
start and the running hash of the frames before it, and stores the states in the attribution
cache so that a later run reads them instead of running the pass again; the shard then loads
only its own frames. Other models run their shard's context from the sequence start.

A shard returns its frames as the bytes of their result files, so the process that assembles
the result (the driver) writes them to disk as they come and holds one shard at a time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings, SequenceExplainer
from avo_xai.attribution.result import FrameAttribution
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.protocol import state_tensors

#: frames per shard unless the user says otherwise (a shard's context costs one window load)
SHARD_FRAMES = 25
#: frames read at a time by the context pass (and where it stores a state)
CONTEXT_CHUNK = 64


@dataclass(frozen=True)
class Shard:
    """Frames ``start:stop`` of sequence ``seq`` for model ``model`` (a display name)."""

    model: str
    seq: str
    start: int
    stop: int

    @property
    def frames(self) -> range:
        return range(self.start, self.stop)

    def __str__(self) -> str:
        return f"{self.model} seq {self.seq} frames {self.start}:{self.stop}"


def plan_shards(models: list[str], seq: str, frames: range, shard_frames: int = SHARD_FRAMES) -> list[Shard]:
    """The shards of ``frames`` for every model; the plan does not depend on the number of
    workers, so a serial and a distributed run do the same arithmetic."""
    if shard_frames < 1:
        raise ValueError("shard_frames must be at least 1")
    return [Shard(m, seq, a, min(a + shard_frames, frames.stop))
            for m in models for a in range(frames.start, frames.stop, shard_frames)]


@dataclass
class ShardStart:
    """Where a shard's window of frames begins: the first frame it loads, the state before the
    pair that ends at ``window + 1`` (None: the model's initial state) and the running hash of
    the frames before the window (None: the window starts at frame 0)."""

    window: int
    state: tuple[np.ndarray, ...] | None = None
    hash_seed: str | None = None


@dataclass
class ContextPlan:
    """The shard starts of one model on one sequence, and what finding them cost.

    ``mode``: ``forward`` (one forward-only pass from the sequence start), ``stored`` (the
    states came from the cache; the frames were only read and hashed), ``from-start`` (every
    shard's window starts at frame 0: nothing to find), ``sequence-start`` (models other than
    the project's own: every shard runs its context from frame 0)."""

    model: str
    starts: dict[int, ShardStart]
    mode: str
    seconds: float = 0.0
    frames_read: int = 0
    states_stored: int = 0

    def record(self) -> dict:
        return {"mode": self.mode, "seconds": round(self.seconds, 3), "frames_read": self.frames_read,
                "states_from_cache": self.states_stored if self.mode == "stored" else 0}


def lookback(settings: AttributionSettings) -> int:
    """How many frames before a shard's first pair its window must hold (motion baselines)."""
    from avo_xai.attribution.baselines import FrameBaseline, parse_baseline

    b = settings.baseline
    if isinstance(b, str):
        try:
            b = parse_baseline(b)
        except Exception:  # an image baseline name
            return 0
    return max(0, -b.offset) if isinstance(b, FrameBaseline) else 0


def _state_key(ckpt, size, running_hash: str) -> str | None:
    if not getattr(ckpt, "sha256", None):
        return None
    ident = f"state v1 {ckpt.sha256} {tuple(size)} {running_hash}"
    return hashlib.sha256(ident.encode()).hexdigest()[:32]


class _StateStore:
    """Recurrent states at chunk boundaries, in the attribution cache (``states/``). A stored
    state is used only if it has the model's state shapes and is finite; a cache that cannot be
    written is skipped (the states are recomputed next time)."""

    def __init__(self, cache: AttributionCache | None, ckpt, size, shapes: list[tuple[int, ...]]) -> None:
        self.root = None if cache is None else cache.root / "states"
        self.ckpt, self.size, self.shapes = ckpt, size, [tuple(sh) for sh in shapes]
        self.cache = cache

    def _path(self, running_hash: str) -> Path | None:
        key = _state_key(self.ckpt, self.size, running_hash)
        return None if key is None or self.root is None else self.root / f"{key}.npz"

    def get(self, running_hash: str) -> tuple[np.ndarray, ...] | None:
        p = self._path(running_hash)
        if p is None or not p.is_file():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                state = tuple(z[f"s{k}"] for k in range(len(z.files)))
        except Exception:  # a damaged entry is recomputed, never trusted
            return None
        if ([tuple(t.shape) for t in state] != self.shapes or any(t.dtype != np.float32 for t in state)
                or not all(np.isfinite(t).all() for t in state)):
            return None  # another model's, tampered or damaged: recomputed
        return state

    def put(self, running_hash: str, state: tuple[np.ndarray, ...]) -> None:
        p = self._path(running_hash)
        if p is None or (self.cache is not None and self.cache.disabled):
            return
        tmp = p.with_name(f".{p.stem}.{os.getpid()}.tmp.npz")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, **{f"s{k}": s for k, s in enumerate(state)})
            os.replace(tmp, p)
        except OSError as err:
            with contextlib.suppress(OSError):
                tmp.unlink()
            if self.cache is not None:
                self.cache.write_failed(err, p)


def _numpy_state(state) -> tuple[np.ndarray, ...] | None:
    return None if state is None else tuple(t.detach().cpu().numpy() for t in state_tensors(state))


def plan_context(model, ckpt, sequence, shards: list[Shard], settings: AttributionSettings,
                 cache: AttributionCache | None = None, name: str = "", progress: bool = False) -> ContextPlan:
    """The start of every shard of one model: one forward-only pass over the frames before the
    last shard (read ``CONTEXT_CHUNK`` at a time, never all at once), keeping the state at each
    shard's window and at every chunk end; states found in the cache are not recomputed."""
    from avo_xai._progress import tqdm
    from avo_xai.models.capabilities import has_batched_context

    t0 = time.perf_counter()
    back = lookback(settings)
    windows = sorted({max(0, s.start - 1 - back) for s in shards})
    if not has_batched_context(model):
        return ContextPlan(name, {s.start: ShardStart(0) for s in shards}, "sequence-start",
                           time.perf_counter() - t0)
    size = tuple(ckpt.input_size)
    like = torch.zeros(1, device=next(model.parameters()).device)
    store = _StateStore(cache, ckpt, size, [tuple(t.shape) for t in state_tensors(model.initial_state(1, like))])
    # chunk ends: every window (the state before its first pair) and every CONTEXT_CHUNK frames
    last = windows[-1]
    ends = sorted(set(windows) | set(range(CONTEXT_CHUNK, last, CONTEXT_CHUNK)))
    ends = [e for e in ends if e > 0]
    at: dict[int, ShardStart] = {0: ShardStart(0)}
    carry = None  # the state after the pair ending at the previous chunk's last frame
    hashes: dict[int, str] = {}  # running hashes of the previous chunk's last two frames
    first = 0  # first frame of the next chunk
    computed = stored = read = 0
    bar = tqdm(total=last, desc=f"context {name or ckpt.arch} seq {sequence.seq}", unit="frame",
               disable=not progress, leave=False)
    for end in ends:
        # frames first..end, and the one before (the first pair's previous frame)
        lo = max(0, first - 1)
        chunk = FrameStack.load(sequence, range(lo, end + 1), size, progress=False,
                                hash_seed=hashes[lo - 1] if lo > 0 else None)
        read += end + 1 - first
        state = store.get(chunk.running_hash(end))
        if state is None:
            initial = None if carry is None else tuple(torch.from_numpy(s) for s in carry)
            state = _numpy_state(run_context(model, chunk, initial_state=initial).final_state)
            store.put(chunk.running_hash(end), state)
            computed += 1
        else:
            stored += 1
        hashes = {f: chunk.running_hash(f) for f in (end - 1, end) if f >= lo}
        if end in windows:
            at[end] = ShardStart(end, state=state, hash_seed=hashes[end - 1])
        carry, first = state, end + 1
        bar.update(end - bar.n)
    bar.close()
    mode = "from-start" if not ends else "stored" if computed == 0 else "forward"
    return ContextPlan(name, {s.start: at[max(0, s.start - 1 - back)] for s in shards}, mode,
                       time.perf_counter() - t0, frames_read=read, states_stored=stored)


def context_task(model, ckpt, data_root, camera, seq, shards, settings, cache_root, name):
    """The shard starts of one model (a runner task, so that on a cluster a GPU worker runs it)."""
    from avo_xai.data.kitti import KittiOdometry

    sequence = KittiOdometry(data_root).sequence(seq, camera=camera)
    cache = AttributionCache(cache_root) if cache_root is not None else None
    return plan_context(model, ckpt, sequence, shards, settings, cache=cache, name=name)


# -- the unit of work ------------------------------------------------------------------------------
@dataclass
class ShardJob:
    """Everything a worker needs for one shard, beside the model itself (sent once per model)."""

    shard: Shard
    checkpoint: object  # what results record of the model (a Checkpoint without weights, or a card)
    data_root: str
    camera: str | None
    settings: AttributionSettings
    start: ShardStart
    method: object = "ig"
    labels: object = None
    T_star: dict[int, np.ndarray] | None = None
    cache_root: str | None = None
    device: str | None = None  # where the worker runs the model (None: where it is)
    progress: bool = False


@dataclass
class ShardReport:
    """What a shard made: each frame's result file (bytes), which were computed and which came
    from the cache, and the cost."""

    shard: Shard
    frames: list[tuple[int, bytes]]
    computed: list[int] = field(default_factory=list)
    cached: list[int] = field(default_factory=list)
    seconds: float = 0.0
    context_seconds: float = 0.0
    pid: int = 0
    host: str = ""
    extras: dict = field(default_factory=dict)
    xi: dict[int, np.ndarray] = field(default_factory=dict)  # the model's estimate of each frame
    started: float = 0.0  # wall-clock times (time.time()) of the shard on its worker
    finished: float = 0.0


def _frame_bytes(fa: FrameAttribution) -> bytes:
    buf = io.BytesIO()
    fa.save(buf)
    return buf.getvalue()


def light_checkpoint(ckpt):
    """``ckpt`` without its weights (what a result records of it), to send to workers."""
    if dataclasses.is_dataclass(ckpt) and hasattr(ckpt, "state_dict"):
        return dataclasses.replace(ckpt, state_dict={})
    return ckpt


def run_shard(job: ShardJob, model) -> ShardReport:
    """Attribute one shard: load its window of frames, its context from the shard start, and
    every frame (from the cache where it is there already)."""
    import socket

    from avo_xai.data.kitti import KittiOdometry

    t0 = time.perf_counter()
    started = time.time()
    shard = job.shard
    if job.device is not None:
        model = model.to(job.device)
    sequence = KittiOdometry(job.data_root).sequence(shard.seq, camera=job.camera)
    engine = SequenceExplainer(model, job.checkpoint, job.settings, name=shard.model, method=job.method,
                               labels=job.labels)
    size = tuple(job.checkpoint.input_size)
    start = job.start
    stack = FrameStack.load(sequence, range(start.window, shard.stop), size, progress=False,
                            hash_seed=start.hash_seed)
    cache = AttributionCache(job.cache_root) if job.cache_root is not None else None
    T_star = None if job.T_star is None else {t: torch.as_tensor(v) for t, v in job.T_star.items()}
    report = ShardReport(shard=shard, frames=[], pid=os.getpid(), host=socket.gethostname())
    # the context is a forward pass over the window (cheap beside attribution), run even when
    # every frame is cached: it gives the model's estimates, which the report sets beside the maps
    c0 = time.perf_counter()
    if start.state is not None:
        context = run_context(model, stack, initial_state=tuple(torch.from_numpy(s) for s in start.state))
    else:
        context = engine.context(stack)
    report.context_seconds = time.perf_counter() - c0
    report.xi = {t: context.xi_at(t).detach().cpu().numpy().astype(np.float64) for t in shard.frames}
    frames = engine.explain_iter(stack, shard.frames, context=context, T_star=T_star, cache=cache,
                                 progress=job.progress)
    for fa in frames:
        report.frames.append((fa.frame, _frame_bytes(fa)))
        # what the cache really gave: an entry that failed its checks was recomputed
        (report.cached if fa.cached else report.computed).append(fa.frame)
    report.extras = dict(engine._extras)
    report.seconds = time.perf_counter() - t0
    report.started, report.finished = started, time.time()
    return report
