"""Where a study's stages run: in this process (``local``, the default) or as Ray tasks (``ray``).

A study (``reproduce``, ``vo study``) declares its stages through a :class:`~posenoise.robustness.stages.StageRunner`:
``runner.run(name, fn, key=..., deps=...)``. The local runner runs each at once, in order. The Ray
runner (:class:`RayRunner`) submits each as a Ray task the moment it is declared, with the tasks of
the stages it reads as the task's arguments, so Ray starts it when they are done and runs every stage
whose inputs are ready side by side (the VO sets of the seeds, the Fig. 8 models, the sweep's memory
builds). Each task runs the stage with an ordinary ``StageRunner`` on the shared output directory:
the stage manifests there stay the one truth, so a killed Ray run resumes like a local one, and a
task retried while its first attempt still runs waits on the stage's lock
(:meth:`~posenoise.robustness.stages.StageRunner.claim`) and then finds it done.

What the driver reads of a stage (a results file, for the report) it reads after
:meth:`StageRunner.done`, which waits for that stage's task (the local runner has nothing to wait
for). Resources: each stage task takes ``cpus_per_stage`` CPUs (default: this process's torch
threads, so a task computes with the threads a local run uses and gives its numbers) and, for the
stages that train on ``runtime.device`` when it is CUDA, one GPU.

The executor names are :func:`posenoise.parallel.parse_executor`'s.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Sequence

from posenoise.errors import PosenoiseError
from posenoise.parallel import parse_executor, start_ray
from posenoise.robustness.stages import StageRunner, runner_for

__all__ = ["RayRunner", "make_runner"]

def make_runner(root: str | os.PathLike, device: str, executor: str = "local", *,
                log: Callable[[str], None] = print, cpus_per_stage: int | None = None) -> StageRunner:
    """The runner of a study under ``root`` whose models train on ``device``, on ``executor``
    (:func:`parse_executor`)."""
    kind, address = parse_executor(executor)
    local = runner_for(root, device, log=log)
    if kind == "local":
        return local
    if ":" in str(device):
        raise PosenoiseError(f"device {device!r} with the ray executor: give cuda or auto (Ray gives each stage "
                             "that trains a GPU of its own)", param="device")
    return RayRunner(local.root, where=local.where, log=log, address=address, cpus_per_stage=cpus_per_stage)


def _plain_runner(root: str, where: str) -> StageRunner:
    """What a RayRunner is inside a task (a stage's function refers to its runner for paths)."""
    return StageRunner(Path(root), log=lambda line: print(line, flush=True), busy="wait", where=where)


def _run_stage(root: str, where: str, name: str, fn: Callable[[Path], Any], key: Any, deps: Sequence[str],
               resumable: bool, *_ready: Any) -> dict[str, Any]:
    """A stage task: the stage run by an ordinary runner in the worker (``_ready``: the finished tasks of
    ``deps``, there only so that Ray waits for them); returns its timing."""
    runner = _plain_runner(root, where)
    runner.run(name, fn, key=key, deps=deps, resumable=resumable)
    return {"name": name, "timing": runner.timings.get(name)}


class RayRunner(StageRunner):
    """A :class:`StageRunner` whose stages run as Ray tasks (module docstring)."""

    concurrent = True

    def __init__(self, root: str | os.PathLike, *, where: str = "", log: Callable[[str], None] = print,
                 address: str | None = None, cpus_per_stage: int | None = None) -> None:
        super().__init__(Path(root), log=log, where=where)
        import torch

        self.cpus_per_stage = int(cpus_per_stage or torch.get_num_threads())
        ray, self._started = start_ray(address, min_cpus=self.cpus_per_stage)
        self._ray, self._pending = ray, {}
        widest = max((n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive")), default=0)
        if widest < self.cpus_per_stage:
            self.abort()
            raise PosenoiseError(f"a stage task asks for {self.cpus_per_stage} CPUs; the widest node of this Ray "
                                 f"cluster has {widest:g}: no stage could ever start", param="cpus_per_stage")
        self._task = ray.remote(_run_stage)
        self.log(f"[ray] stages as Ray tasks of {self.cpus_per_stage} CPU(s) each on "
                 f"{int(ray.cluster_resources().get('CPU', 0))} CPU(s)")

    def __reduce__(self):  # inside a task, the runner its stage's function refers to is a plain one
        return _plain_runner, (str(self.root), self.where)

    def run(self, name: str, fn: Callable[[Path], Any], *, key: Any = None, deps: Sequence[str] = (),
            resumable: bool = False, gpu: bool = False) -> Path:
        """Submit stage ``name`` as a task that starts when the tasks of ``deps`` have finished; returns
        its directory at once (read its outputs after :meth:`done`)."""
        if name in self._pending:
            return self.path(name)
        ready = [self._pending[d] for d in deps if d in self._pending]
        gpus = 1 if gpu and self.where.startswith("cuda") else 0
        task = self._task.options(num_cpus=self.cpus_per_stage, num_gpus=gpus, name=name)
        self._pending[name] = task.remote(str(self.root), self.where, name, fn, key, list(deps), resumable, *ready)
        return self.path(name)

    def done(self, name: str) -> Path:
        """Stage ``name``'s directory once its task has finished (a failed task raises here)."""
        ref = self._pending.pop(name, None)
        if ref is not None:
            try:
                result = self._ray.get(ref)
            except self._ray.exceptions.RayTaskError as exc:
                cause = exc.cause if isinstance(getattr(exc, "cause", None), Exception) else exc
                if isinstance(cause, PosenoiseError):
                    raise cause from None
                raise PosenoiseError(f"stage {name!r} (or a stage it reads) failed on Ray: "
                                     f"{type(cause).__name__}: {str(cause).strip().splitlines()[-1:]}") from None
            except self._ray.exceptions.RayError as exc:  # a worker lost, out of memory, cancelled
                raise PosenoiseError(f"stage {name!r} did not finish on Ray: {type(exc).__name__}") from None
            if result.get("timing") is not None:
                self.timings[name] = result["timing"]
        return self.path(name)

    def wait_all(self) -> None:
        """Wait for every stage declared so far (their timings join :attr:`timings`)."""
        for name in list(self._pending):
            self.done(name)

    def complete(self, name: str, key: Any = None, deps: Sequence[str] = (), *, record: bool = False) -> bool:
        for d in (name, *deps):  # their digests exist once their tasks are done
            if d in self._pending:
                self.done(d)
        return super().complete(name, key, deps, record=record)

    def abort(self) -> None:
        """Cancel every task still pending and stop the Ray this runner started (after a failure)."""
        for ref in self._pending.values():
            self._ray.cancel(ref, force=True)
        self._pending.clear()
        if self._started:
            self._ray.shutdown()
            self._started = False

    def check(self, name: str, key_hash: str, *, record: bool = False) -> str | None:
        if name in self._pending:
            self.done(name)
        return super().check(name, key_hash, record=record)

    def finish(self) -> None:
        """Wait for every task (the first failure cancels the rest and raises), then stop the Ray this
        runner started."""
        try:
            self.wait_all()
        except BaseException:
            self.abort()
            raise
        self.abort()
