"""Runners: map a task function over jobs and hand back the results as they finish.

Ray does the scheduling, retries and data transfer; this module only starts or joins a cluster,
asks for the resources a task needs (a CPU, or a GPU with ``--device cuda``) and reports
progress over all frames of all tasks.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol

from avo_xai._progress import tqdm
from avo_xai.errors import AvoXaiError

#: how often Ray reruns a task whose worker process died (the task's frames already finished
#: are in the attribution cache, so a retry recomputes only what was lost)
TASK_RETRIES = 3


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
        if not ray.is_initialized():
            # workers find the project (and a user's own model files) as the driver does
            env = {"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in (os.getcwd(), os.environ.get("PYTHONPATH", ""))
                                                              if p)}}
            kwargs = dict(include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                          runtime_env=env)
            try:
                if address is not None:
                    ray.init(address=address, **kwargs)
                else:
                    ray.init(num_cpus=workers, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                where = f"the Ray cluster at {address}" if address else "a local Ray cluster"
                first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
                raise AvoXaiError(f"could not start or join {where} ({first}); check --ray-address "
                                  "(ray start --head prints it)") from None
            self._started = True
        resources = ray.cluster_resources()
        self.workers = int(workers or resources.get("CPU", 1))
        if gpus_per_task and resources.get("GPU", 0) < gpus_per_task:
            raise AvoXaiError(f"--device cuda asks Ray for {gpus_per_task:g} GPU a task, and the cluster has "
                              f"{resources.get('GPU', 0):g}; add GPU nodes or use --device cpu")
        # start the worker processes and their imports (torch, the engine) now, while the
        # driver loads models and frames, not when the first shard arrives
        warm = ray.remote(_warm_up).options(num_cpus=1, num_gpus=gpus_per_task or 0)
        self._warming = [warm.remote() for _ in range(self.workers)]

    def share(self, obj):
        return self._ray.put(obj)

    def map(self, fn, args, weights=None, desc="", progress=True) -> Iterator:
        ray = self._ray
        weights = list(weights) if weights is not None else [1] * len(args)
        opts = {"max_retries": self.retries, "num_cpus": 1}
        if self.gpus_per_task:
            opts["num_gpus"] = self.gpus_per_task
        task = ray.remote(fn).options(**opts)
        pending = {task.remote(*a): w for a, w in zip(args, weights)}
        with tqdm(total=sum(weights), desc=desc, unit="frame", disable=not progress) as bar:
            try:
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
            finally:
                for ref in pending:  # an error or an interrupt: stop what is still queued
                    ray.cancel(ref, force=True)

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False

    def describe(self) -> dict:
        return {"runner": "ray", "workers": self.workers, "address": self.address or "local",
                "gpus_per_task": self.gpus_per_task, "task_retries": self.retries,
                "ray": self._ray.__version__}


def _warm_up() -> int:
    import avo_xai.analyses.saliency  # noqa: F401  (what every shard imports)
    import avo_xai.attribution.shards  # noqa: F401

    return os.getpid()


def make_runner(workers: int | None = None, address: str | None = None, device: str | None = None):
    """The runner the CLI options ask for: serial without ``--workers``/``--ray-address``."""
    if workers is None and address is None:
        return SerialRunner()
    if workers is not None and workers < 1:
        raise AvoXaiError(f"--workers {workers}: give 1 or more worker processes")
    gpus = 1.0 if device is not None and str(device).startswith("cuda") else 0.0
    return RayRunner(workers=workers, address=address, gpus_per_task=gpus)
