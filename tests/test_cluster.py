"""Sharded attribution (issue 16): shard starts from one forward pass equal the whole pass, a
run on a local Ray cluster of two workers equals the serial run, a worker killed mid-run has
its shard retried with every frame once, and a rerun after an interrupted driver recomputes
nothing that was finished."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from avo_xai.analyses.saliency import run_saliency
from avo_xai.attribution.cache import AttributionCache
from avo_xai.attribution.engine import AttributionSettings
from avo_xai.attribution.result import AttributionResult, StoredFrames
from avo_xai.attribution.shards import plan_context, plan_shards
from avo_xai.data.kitti import KittiOdometry
from avo_xai.inference.frames import FrameStack
from avo_xai.inference.recurrent import run_context
from avo_xai.models.vonet.checkpoint import load_checkpoint
from avo_xai.viz.overlay import StreamingClip, shared_clip

SETTINGS = AttributionSettings(steps=4, warn_above=float("inf"))  # untrained models: no completeness warnings


def _models(tiny_checkpoints, archs=("avo", "deepvo")):
    out = {}
    for arch in archs:
        ckpt = load_checkpoint(tiny_checkpoints[arch])
        out[arch] = (ckpt.build_model(), ckpt)
    return out


def _maps(fa) -> np.ndarray:
    return np.concatenate([fa.prev.ravel(), fa.cur.ravel()]).astype(np.float64)


def _rel_l2(a, b) -> float:
    return float(np.linalg.norm(_maps(a) - _maps(b)) / max(np.linalg.norm(_maps(a)), 1e-30))


def test_shard_starts_equal_the_whole_forward_pass(kitti_mini, tiny_checkpoints, tmp_path):
    """The state and running hash the context pass gives each shard are those of one pass from
    frame 0; a second pass reads the states from the cache."""
    model, ckpt = _models(tiny_checkpoints, ("avo",))["avo"]
    seq = KittiOdometry(kitti_mini).sequence("06")
    whole = FrameStack.load(seq, range(0, 16), ckpt.input_size, progress=False)
    ctx = run_context(model, whole)
    shards = plan_shards(["avo"], "06", range(1, 16), shard_frames=4)
    cache = AttributionCache(tmp_path / "c")
    plan = plan_context(model, ckpt, seq, shards, SETTINGS, cache=cache, name="avo")
    assert plan.mode == "forward" and sorted(plan.starts) == [1, 5, 9, 13]
    for s in shards[1:]:
        start = plan.starts[s.start]
        assert start.window == s.start - 1
        want = ctx.state_before(s.start)
        for got, ref in zip(start.state, want):
            np.testing.assert_allclose(got, ref.numpy(), rtol=1e-6, atol=1e-7)
        window = FrameStack.load(seq, range(start.window, s.stop), ckpt.input_size, progress=False,
                                 hash_seed=start.hash_seed)
        assert [window.running_hash(t) for t in s.frames] == [whole.running_hash(t) for t in s.frames]
    again = plan_context(model, ckpt, seq, shards, SETTINGS, cache=cache, name="avo")
    assert again.mode == "stored"
    for k in plan.starts:
        for a, b in zip(plan.starts[k].state or (), again.starts[k].state or ()):
            assert np.array_equal(a, b)


def test_shard_window_needs_its_seed(kitti_mini, tiny_checkpoints):
    from avo_xai.attribution.engine import SequenceExplainer
    from avo_xai.errors import AvoXaiError

    model, ckpt = _models(tiny_checkpoints, ("avo",))["avo"]
    seq = KittiOdometry(kitti_mini).sequence("06")
    window = FrameStack.load(seq, range(4, 8), ckpt.input_size, progress=False)
    with pytest.raises(AvoXaiError, match="hash seed"):
        SequenceExplainer(model, ckpt, SETTINGS).explain(window, range(5, 8), progress=False)


def test_streaming_clip_is_the_percentile_of_all_maps():
    rng = np.random.default_rng(3)
    for q in (0.0, 50.0, 99.0, 99.9, 100.0):
        maps = [rng.gamma(0.4, size=rng.integers(2, 40, size=2)).astype(np.float32) for _ in range(7)]
        acc = StreamingClip(sum(m.size for m in maps), q)
        for m in maps:
            acc.add(m)
        assert acc.value() == pytest.approx(shared_clip(maps, q), rel=1e-6)
    with pytest.raises(ValueError, match="expected"):
        StreamingClip(10).value()


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_distributed_run_equals_serial(kitti_mini, tiny_checkpoints, tmp_path):
    """Two Ray workers, shards of three frames over two models: the same maps, values and
    estimates as the serial run of the same settings (one thread each, as Ray's workers)."""
    pytest.importorskip("ray")
    from avo_xai.cluster import RayRunner, SerialRunner

    torch.set_num_threads(1)
    models = _models(tiny_checkpoints)
    seq = KittiOdometry(kitti_mini).sequence("06")
    frames = range(1, 12)
    serial = run_saliency(models, seq, frames, SETTINGS, progress=False, runner=SerialRunner(), shard_frames=3)
    from avo_xai.errors import AvoXaiError

    runner = RayRunner(workers=2)
    try:
        dist = run_saliency(models, seq, frames, SETTINGS, progress=False, runner=runner, shard_frames=3)
        with pytest.raises(AvoXaiError, match="asks Ray for 1 GPU a task, and the cluster has 0"):
            RayRunner(gpus_per_task=1.0)  # --device cuda on a cluster without GPUs
    finally:
        runner.close()
    assert len({s["pid"] for s in dist.shards}) == 2  # both workers took shards
    assert {s["pid"] for s in dist.shards}.isdisjoint({os.getpid()})
    for name in models:
        a, b = serial.results[name], dist.results[name]
        assert isinstance(b.frames, StoredFrames) and b.frame_indices == list(frames)
        for fa, fb in zip(a.frames, b.frames):
            assert fa.frame == fb.frame and _rel_l2(fa, fb) <= 1e-6
            assert fa.f_input == pytest.approx(fb.f_input, rel=1e-6, abs=1e-9)
        for t in frames:
            np.testing.assert_allclose(serial.xi[name][t], dist.xi[name][t], rtol=1e-6, atol=1e-8)
    assert sorted(t for s in dist.shards for t in s["computed"]) == sorted(list(frames) * 2)


def _cli_env(cache: Path) -> dict:
    env = dict(os.environ, AVO_XAI_CACHE=str(cache), OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env.pop("PYTEST_XDIST_WORKER", None)
    return env


def _saliency_cmd(kitti_mini, tiny_checkpoints, out, *extra) -> list[str]:
    models = f"{tiny_checkpoints['avo']},{tiny_checkpoints['deepvo']}"
    return [sys.executable, "-m", "avo_xai.cli.main", "saliency", "--seq", "06", "--frames", "1:16", "--kitti-root",
            str(kitti_mini), "--models", models, "--steps", "96", "--shard-frames", "3", "--out", str(out), *extra]


def _cached_frames(cache: Path) -> int:
    """Finished cache entries: a write in progress is a hidden temporary (``.KEY.PID.tmp.npz``)
    until it is renamed, and a kill can leave one behind."""
    return sum(1 for p in (cache / "attributions").rglob("*.npz")
               if "states" not in p.parts and not p.name.startswith("."))


def _wait_for(cond, proc, timeout=240.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def _shards(out: Path) -> list[dict]:
    return json.loads((out / "manifest.json").read_text())["shards"]


def _check_every_frame_once(out: Path) -> None:
    models = json.loads((out / "manifest.json").read_text())["models"]
    assert len(models) == 2
    for name in models:
        res = AttributionResult.load(out / name)
        assert [f.frame for f in res.frames] == list(range(1, 16))
    shards = _shards(out)
    done = sorted((s["model"], t) for s in shards for t in s["computed"] + s["cached"])
    assert done == sorted((m, t) for m in models for t in range(1, 16))  # each frame once


@pytest.mark.slow
def test_rerun_after_killed_driver_recomputes_nothing_finished(kitti_mini, tiny_checkpoints, tmp_path):
    cache, out = tmp_path / "cache", tmp_path / "out"
    cmd = _saliency_cmd(kitti_mini, tiny_checkpoints, out)
    proc = subprocess.Popen(cmd, env=_cli_env(cache), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert _wait_for(lambda: _cached_frames(cache) >= 7, proc), proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert not out.exists()  # nothing half-written
    finished = _cached_frames(cache)
    assert 7 <= finished < 30
    done = subprocess.run(cmd, env=_cli_env(cache), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    shards = _shards(out)
    cached = sum(len(s["cached"]) for s in shards)
    assert cached == finished  # every frame finished before the kill came from the cache
    assert sum(len(s["computed"]) for s in shards) == 30 - finished
    _check_every_frame_once(out)
    assert f"{finished} frames came from the attribution cache" in done.stdout


def _task_pids(name: str = "ray::run_shard") -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "cmdline").read_bytes().replace(b"\0", b" ").startswith(name.encode()):
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


@pytest.fixture
def stale_ray_dir():
    """A Ray temp folder (RAY_TMPDIR) whose ``ray/ray_current_cluster`` names a head that died:
    what ``ray start --head`` leaves behind when its head is killed. Short, under /tmp, for
    the length limit of the Unix sockets Ray makes in it; the machine's own /tmp/ray is not
    touched."""
    import shutil
    import tempfile

    root = Path(tempfile.mkdtemp(prefix="avo-ray-", dir="/tmp"))
    (root / "ray").mkdir()
    (root / "ray" / "ray_current_cluster").write_text("127.0.0.1:1")  # nothing listens on port 1
    try:
        yield root
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_worker_killed_mid_run_is_retried(kitti_mini, tiny_checkpoints, tmp_path, stale_ray_dir):
    """SIGKILL to a worker process running a shard: Ray reruns the task, the frames that shard
    finished before it died come from the cache, and every frame is in the result once. The
    run starts its own cluster, though a dead head's ray_current_cluster file is where Ray
    looks for one (issue 34: it failed with "check --ray-address", none given)."""
    pytest.importorskip("ray")
    cache, out = tmp_path / "cache", tmp_path / "out"
    cmd = _saliency_cmd(kitti_mini, tiny_checkpoints, out, "--workers", "2")
    env = dict(_cli_env(cache), RAY_TMPDIR=str(stale_ray_dir))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    try:
        # a worker that is running a shard and has finished at least one of its frames
        assert _wait_for(lambda: _task_pids() and _cached_frames(cache) >= 2, proc), proc.stderr.read()[-2000:]
        killed = _task_pids()[0]
        os.kill(killed, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=400)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr[-2000:]
    assert "2 Ray workers" in stdout
    assert list((stale_ray_dir / "ray").glob("session_*"))  # Ray used the folder of the stale file
    _check_every_frame_once(out)
    assert killed not in {s["pid"] for s in _shards(out)}  # the killed attempt reported nothing


def test_workers_without_ray_is_one_line(monkeypatch, tmp_path):
    from avo_xai.cluster import make_runner
    from avo_xai.errors import AvoXaiError

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(AvoXaiError, match=r"pip install 'avo-xai\[cluster\]'"):
        make_runner(workers=2)
    with pytest.raises(AvoXaiError, match="--workers 0"):
        make_runner(workers=0)


def test_saliency_over_a_list_of_sequences_and_all_frames(kitti_mini, tiny_checkpoints, tmp_path, capsys):
    import shutil

    from avo_xai.cli.main import main

    root = tmp_path / "kitti"
    shutil.copytree(kitti_mini, root)
    seqs = root / "sequences"
    shutil.copytree(seqs / "06", seqs / "07")
    for f in sorted((seqs / "07" / "image_0").glob("*.png"))[6:]:
        f.unlink()
    (seqs / "07" / "times.txt").write_text("".join(f"{0.1 * k:.6e}\n" for k in range(6)))
    if (root / "poses" / "06.txt").is_file():
        lines = (root / "poses" / "06.txt").read_text().splitlines()[:6]
        (root / "poses" / "07.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "runs"
    try:
        main(["saliency", "--seq", "06-07", "--frames", "all", "--kitti-root", str(root), "--models",
              str(tiny_checkpoints["avo"]), "--steps", "2", "--no-cache", "--out", str(out)])
    except SystemExit as e:
        assert e.code in (0, None), capsys.readouterr().err
    name = json.loads((out / "saliency-06-1-16" / "manifest.json").read_text())["models"][0]
    seq6 = AttributionResult.load(out / "saliency-06-1-16" / name)
    seq7 = AttributionResult.load(out / "saliency-07-1-6" / name)
    assert seq6.frame_indices == list(range(1, 16)) and seq7.frame_indices == list(range(1, 6))
    assert seq6.seq == "06" and seq7.seq == "07"


@pytest.mark.parametrize("command", ["loss", "trust", "scenarios", "segment"])
def test_single_sequence_commands_refuse_a_list(command, capsys):
    from avo_xai.cli.main import main

    extra = ["--segmenter", "x"] if command == "segment" else []
    assert main([command, "--seq", "03-05", *extra]) == 1
    err = capsys.readouterr().err
    assert f"avo-xai {command} runs one sequence at a time" in err and len(err.strip().splitlines()) == 1


def test_shards_with_a_motion_baseline_equal_one_pass(kitti_mini, tiny_checkpoints):
    """A frame-K baseline reads K frames before a shard's first pair: its window holds them, and
    the maps equal those of one explain over the whole stack (up to the float16 of the files)."""
    from avo_xai.attribution.engine import SequenceExplainer
    from avo_xai.cluster import SerialRunner

    torch.set_num_threads(1)
    model, ckpt = _models(tiny_checkpoints, ("avo",))["avo"]
    seq = KittiOdometry(kitti_mini).sequence("06")
    settings = AttributionSettings(steps=4, baseline="frame-3", warn_above=float("inf"))
    frames = range(4, 14)
    sharded = run_saliency({"avo": (model, ckpt)}, seq, frames, settings, progress=False, runner=SerialRunner(),
                           shard_frames=3).results["avo"]
    whole = FrameStack.load(seq, range(0, 14), ckpt.input_size, progress=False)
    ref = SequenceExplainer(model, ckpt, settings, name="avo").explain(whole, frames, progress=False)
    for a, b in zip(ref.frames, sharded.frames):
        assert a.frame == b.frame and _rel_l2(a, b) <= 2e-3
        assert a.f_baseline == pytest.approx(b.f_baseline, rel=1e-5, abs=1e-7)


def test_a_remote_cluster_device_is_not_checked_here():
    from avo_xai._device import resolve_device
    from avo_xai.errors import AvoXaiError

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the local check passes either way")
    with pytest.raises(AvoXaiError, match="no CUDA device"):
        resolve_device("cuda")
    assert resolve_device("cuda:1", here=False) == torch.device("cuda:1")
    with pytest.raises(AvoXaiError, match="not a device"):
        resolve_device("mps", here=False)


USER_MODEL = '''
import torch


class Brightness(torch.nn.Module):
    input_size = (32, 96)
    context = "none"

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(2.0))

    def step(self, pair, state):
        speed = self.w * ((pair[:, 3:] - pair[:, :3]) ** 2).mean(dim=(1, 2, 3)) + 0.3
        z = torch.zeros_like(speed)
        return torch.stack([z, z, speed, z, z, z], 1), None


def build():
    return Brightness()
'''


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_a_python_model_runs_on_ray_workers_as_in_this_process(kitti_mini, tmp_path):
    """The model file exists only in the driver: its module travels by value to the workers,
    which give the serial run's maps; --workers beyond the CPUs is bounded by them."""
    pytest.importorskip("ray")
    from avo_xai.cluster import RayRunner, SerialRunner
    from avo_xai.models.registry import load_model

    path = tmp_path / "brightness_model.py"
    path.write_text(USER_MODEL)
    model, card = load_model(f"python:{path}")
    models = {"python:brightness_model": (model, card)}
    seq = KittiOdometry(kitti_mini).sequence("06")
    frames = range(1, 7)
    serial = run_saliency(models, seq, frames, SETTINGS, progress=False, runner=SerialRunner(), shard_frames=3)
    runner = RayRunner(workers=2)
    try:
        dist = run_saliency(models, seq, frames, SETTINGS, progress=False, runner=runner, shard_frames=3)
        with pytest.warns(UserWarning, match="--workers 1000 is more than the"):
            big = RayRunner(workers=1000)
        assert big.workers <= (os.cpu_count() or 1)
    finally:
        runner.close()
    assert {s["pid"] for s in dist.shards}.isdisjoint({os.getpid()})
    for fa, fb in zip(serial.results["python:brightness_model"].frames, dist.results["python:brightness_model"].frames):
        assert fa.frame == fb.frame and _rel_l2(fa, fb) <= 1e-6


def test_ray_address_auto_names_a_stale_address_file(stale_ray_dir, monkeypatch):
    """``--ray-address auto`` reads the file a dead head left: a one-line error naming it, in
    seconds, without starting Ray."""
    pytest.importorskip("ray")
    from avo_xai.cluster import make_runner
    from avo_xai.errors import AvoXaiError

    monkeypatch.setenv("RAY_TMPDIR", str(stale_ray_dir))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    t0 = time.perf_counter()
    with pytest.raises(AvoXaiError) as err:
        make_runner(address="auto")
    assert str(err.value).startswith(f"--ray-address auto: {stale_ray_dir / 'ray' / 'ray_current_cluster'} names the "
                                     "Ray head 127.0.0.1:1, and none answers there")
    assert time.perf_counter() - t0 < 15


@pytest.mark.parametrize("address, words", [("127.0.0.1:1", "no Ray head answers there"),
                                            ("127.0.0.1:99999", "a port from 1 to 65535"),
                                            ("nonsense", "give HOST:PORT")])
def test_an_unreachable_ray_address_fails_within_seconds(address, words):
    pytest.importorskip("ray")
    from avo_xai.cluster import make_runner
    from avo_xai.errors import AvoXaiError

    t0 = time.perf_counter()
    with pytest.raises(AvoXaiError, match=words):
        make_runner(address=address)
    assert time.perf_counter() - t0 < 15
