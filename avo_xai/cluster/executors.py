"""Runners: map a task function over jobs and hand back the results as they finish.

Ray does the scheduling, retries and data transfer; this module only starts or joins a cluster,
asks for the resources a task needs (a CPU, or a GPU with ``--device cuda``) and reports
progress over all frames of all tasks.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Protocol

from avo_xai._progress import tqdm
from avo_xai.errors import AvoXaiError

#: how often Ray reruns a task whose worker process died (the task's frames already finished
#: are in the attribution cache, so a retry recomputes only what was lost)
TASK_RETRIES = 3
#: how long the check of --ray-address waits for the head to answer
ADDRESS_TIMEOUT_S = 5.0


class Runner(Protocol):
    """Runs ``fn(*args)`` for each argument tuple; yields the results in completion order."""

    workers: int
    kind: str  # "serial" or "ray"

    def share(self, obj):
        """A handle of a large object (a model) that every task can read without a copy each."""

    def map(self, fn: Callable, args: Sequence[tuple], weights: Sequence[int] | None = None,
            desc: str = "", progress: bool = True) -> Iterator:
        ...

    def close(self) -> None:
        ...

    def describe(self) -> dict:
        """What the manifest records of the runner."""


class SerialRunner:
    """Every task in this process, one after the other."""

    workers = 1
    kind = "serial"

    def share(self, obj):
        return obj

    def map(self, fn, args, weights=None, desc="", progress=True) -> Iterator:
        weights = list(weights) if weights is not None else [1] * len(args)
        with tqdm(total=sum(weights), desc=desc, unit="frame", disable=not progress) as bar:
            for a, w in zip(args, weights):
                yield fn(*a)
                bar.update(w)

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {"runner": "serial", "workers": 1}


def _ray():
    try:
        import ray
    except ImportError:
        raise AvoXaiError("--workers and --ray-address run on Ray, which is not installed; "
                          "pip install 'avo-xai[cluster]'") from None
    return ray


class RayRunner:
    """Tasks on Ray: a local cluster of ``workers`` worker processes, or the running cluster at
    ``address``. With ``gpus_per_task`` each task asks Ray for that many GPUs."""

    kind = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None,
                 gpus_per_task: float = 0.0, retries: int = TASK_RETRIES) -> None:
        ray = _ray()
        self._ray = ray
        self.address = address
        self.gpus_per_task = gpus_per_task
        self.retries = retries
        self._started = False
        if address is not None:
            _check_address(address)  # seconds, not Ray's endless retries against nothing
        if workers is not None and address is None:
            cpus = os.cpu_count() or 1
            if workers > cpus:
                # more worker processes than cores only compete for them (and for memory)
                warnings.warn(f"--workers {workers} is more than the {cpus} CPUs of this machine; running {cpus}",
                              stacklevel=3)
                workers = cpus
        if not ray.is_initialized():
            # a lost head ends the driver within seconds, not after Ray's minute of reconnecting
            os.environ.setdefault("RAY_gcs_rpc_server_reconnect_timeout_s", "10")
            # workers find the project (and a user's own model files) as the driver does
            env = {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in (os.getcwd(), os.environ.get("PYTHONPATH", ""))
                                                              if p)}}
            kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                          runtime_env=env)
            try:
                if address is not None:
                    ray.init(address=address, **kwargs)
                else:
                    # "local": this run's own cluster, never a head that runs on this machine, or
                    # the one a ray_current_cluster file (or RAY_ADDRESS) names after it died
                    ray.init(address="local", num_cpus=workers, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                if address is not None:
                    raise AvoXaiError(f"could not join the Ray cluster at {address} ({first}); check --ray-address "
                                      "(ray start --head prints it)") from None
                raise AvoXaiError(f"--workers {workers}: could not start a local Ray cluster ({first}); without "
                                  "--workers the run goes on in this process") from None
            self._started = True
        resources = ray.cluster_resources()
        cluster_cpus = int(resources.get("CPU", 1))
        if workers is not None and workers > cluster_cpus:
            warnings.warn(f"--workers {workers} is more than the {cluster_cpus} CPUs of the Ray cluster; "
                          f"running {cluster_cpus}", stacklevel=3)
            workers = cluster_cpus
        self.workers = int(workers or cluster_cpus)
        if gpus_per_task and resources.get("GPU", 0) < gpus_per_task:
            raise AvoXaiError(f"--device cuda asks Ray for {gpus_per_task:g} GPU a task, and the cluster has "
                              f"{resources.get('GPU', 0):g}; add GPU nodes or use --device cpu")
        # start the worker processes and their imports (torch, the engine) now, while the
        # driver loads models and frames, not when the first shard arrives
        warm = ray.remote(_warm_up).options(num_cpus=1, num_gpus=gpus_per_task or 0)
        self._warming = [warm.remote() for _ in range(self.workers)]

    def share(self, obj):
        _ship_user_modules(self._ray)
        return self._ray.put(obj)

    def map(self, fn, args, weights=None, desc="", progress=True) -> Iterator:
        ray = self._ray
        weights = list(weights) if weights is not None else [1] * len(args)
        opts = {"max_retries": self.retries, "num_cpus": 1}
        if self.gpus_per_task:
            opts["num_gpus"] = self.gpus_per_task
        _ship_user_modules(ray)
        task = ray.remote(fn).options(**opts)
        lost = (ray.exceptions.RaySystemError, ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                ray.exceptions.ObjectLostError, ray.exceptions.GetTimeoutError, ConnectionError)
        pending = {}
        with tqdm(total=sum(weights), desc=desc, unit="frame", disable=not progress) as bar:
            try:
                pending = {task.remote(*a): w for a, w in zip(args, weights)}
                while pending:
                    done, _ = ray.wait(list(pending), num_returns=1)
                    for ref in done:
                        w = pending.pop(ref)
                        try:
                            result = ray.get(ref)
                        except ray.exceptions.RayTaskError as err:  # the task's own exception
                            raise err.as_instanceof_cause() from None
                        bar.update(w)
                        yield result
            except lost as err:
                pending = {}
                where = f"the Ray cluster at {self.address}" if self.address else "the local Ray cluster"
                raise AvoXaiError(f"lost {where} ({type(err).__name__}); the frames finished so far are in the "
                                  "attribution cache: rerun the same command to resume") from None
            finally:
                for ref in pending:  # an error or an interrupt: stop what is still queued
                    with contextlib.suppress(Exception):
                        ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False

    def describe(self) -> dict:
        return {"runner": "ray", "workers": self.workers, "address": self.address or "local",
                "gpus_per_task": self.gpus_per_task, "task_retries": self.retries,
                "ray": self._ray.__version__}


def ray_address_file() -> Path:
    """Where ``ray start --head`` records its head's address, which Ray reads for ``auto`` (a head
    that died leaves it behind)."""
    try:
        from ray._common.utils import get_ray_address_file

        return Path(get_ray_address_file(None))
    except (ImportError, AttributeError, TypeError):  # another Ray version: its documented default
        tmp = os.environ.get("RAY_TMPDIR") or (os.environ.get("TMPDIR") if sys.platform.startswith("linux") else None)
        return Path(tmp or "/tmp") / "ray" / "ray_current_cluster"


def _check_auto() -> None:
    """``--ray-address auto``: the head RAY_ADDRESS or Ray's address file names must answer."""
    env = os.environ.get("RAY_ADDRESS", "").strip()
    if env and env not in ("auto", "local"):
        _check_address(env)
        return
    path = ray_address_file()
    try:
        recorded = path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return  # no record: Ray looks for a head itself, and says so when there is none
    host, sep, port = recorded.rpartition(":")
    try:
        if not sep or not port.isdigit():
            raise OSError("not HOST:PORT")
        with socket.create_connection((host.strip("[]"), int(port)), timeout=ADDRESS_TIMEOUT_S):
            pass
    except (OSError, ValueError):
        raise AvoXaiError(f"--ray-address auto: {path} names the Ray head {recorded or '(nothing)'}, and none "
                          "answers there (a head that died leaves the file behind); delete the file, start a head "
                          "with ray start --head, or give --ray-address HOST:PORT") from None


def _check_address(address: str) -> None:
    """A one-line error within seconds for an address where no Ray head listens."""
    if address == "local":
        return
    if address == "auto":
        _check_auto()
        return
    text = address.removeprefix("ray://")
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise AvoXaiError(f"--ray-address {address}: give HOST:PORT with a port from 1 to 65535, as "
                          "ray start --head prints it")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=ADDRESS_TIMEOUT_S):
            pass
    except OSError as err:
        raise AvoXaiError(f"--ray-address {address}: no Ray head answers there ({err.strerror or type(err).__name__}); "
                          "start one with ray start --head, or check the address") from None


def _ship_user_modules(ray) -> None:
    """Users' model files exist only in the driver's process: pickle their modules by value, so
    that the workers get the code with the model instead of importing it by name."""
    from avo_xai.models.user_module import USER_MODULES

    for module in USER_MODULES.values():
        ray.cloudpickle.register_pickle_by_value(module)


def _warm_up() -> int:
    import avo_xai.attribution.shards  # noqa: F401  (what every shard imports)

    return os.getpid()


def make_runner(workers: int | None = None, address: str | None = None, device: str | None = None):
    """The runner the CLI options ask for: serial without ``--workers``/``--ray-address``."""
    if workers is None and address is None:
        return SerialRunner()
    if workers is not None and workers < 1:
        raise AvoXaiError(f"--workers {workers}: give 1 or more worker processes")
    gpus = 1.0 if device is not None and str(device).startswith("cuda") else 0.0
    return RayRunner(workers=workers, address=address, gpus_per_task=gpus)
