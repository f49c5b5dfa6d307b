"""Where shards run: in this process (:class:`SerialRunner`) or on a Ray cluster
(:class:`RayRunner`, the ``cluster`` extra), behind one small interface."""

from avo_xai.cluster.executors import RayRunner, Runner, SerialRunner, make_runner

__all__ = ["RayRunner", "Runner", "SerialRunner", "make_runner"]
