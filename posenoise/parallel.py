"""Executors: where independent pieces of work run, here (``local``) or as Ray tasks (``ray``).

``ray`` starts a local Ray with this machine's CPUs for the run and stops it after; ``ray:auto``
joins the cluster ``ray start`` made (the ``RAY_ADDRESS`` of this machine); ``ray:HOST:PORT`` or
``ray:ray://HOST:PORT`` a given one. Ray is an optional extra: ``pip install posenoise[ray]``.
:class:`posenoise.robustness.executors.RayRunner` runs a study's stages this way; :func:`map_tasks`
runs a list of independent calls (``noise sweep``'s grid).
"""

from __future__ import annotations

import os
from typing import Any, Callable, Sequence

from posenoise.errors import PosenoiseError

__all__ = ["EXECUTOR_HELP", "parse_executor", "start_ray", "map_tasks"]

EXECUTOR_HELP = "local (this process, the default), ray (a local Ray started for the run), ray:auto or ray:ADDRESS"


def parse_executor(text: str) -> tuple[str, str | None]:
    """``("local", None)`` or ``("ray", address or None)`` from ``local`` / ``ray`` / ``ray:ADDRESS``."""
    kind, sep, address = str(text).strip().partition(":")
    if kind == "local" and not sep:
        return "local", None
    if kind == "ray" and (not sep or address):
        return "ray", address or None
    raise PosenoiseError(f"executor must be {EXECUTOR_HELP}. Got {text!r}", param="executor")


def start_ray(address: str | None, *, min_cpus: int = 1):
    """The ``ray`` module, initialised: joined to ``address``, or (None) a local Ray of this machine's
    CPUs with a small object store. Returns ``(ray, started)``: ``started`` when this call started it
    (shut it down after)."""
    try:
        import ray
    except ImportError:
        raise PosenoiseError("the ray executor needs Ray: pip install 'posenoise[ray]'", param="executor") from None
    if ray.is_initialized():
        return ray, False
    if address is None:
        ray.init(num_cpus=max(os.cpu_count() or 1, min_cpus), include_dashboard=False,
                 object_store_memory=256 * 1024 * 1024, log_to_driver=True, configure_logging=False)
    else:
        ray.init(address=address, log_to_driver=True, configure_logging=False)
    return ray, True


def map_tasks(fn: Callable[..., Any], calls: Sequence[tuple], executor: str = "local", *,
              cpus_per_task: int = 1) -> list[Any]:
    """``[fn(*args) for args in calls]``, in order: here, or (``ray``) each call a Ray task of
    ``cpus_per_task`` CPUs, side by side."""
    kind, address = parse_executor(executor)
    if kind == "local":
        return [fn(*args) for args in calls]
    ray, started = start_ray(address, min_cpus=cpus_per_task)
    try:
        task = ray.remote(num_cpus=cpus_per_task)(fn)
        return ray.get([task.remote(*args) for args in calls])
    finally:
        if started:
            ray.shutdown()
