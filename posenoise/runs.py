"""The ``--out DIR`` of every command: ``config.yaml``, ``results.json`` and artifacts, written atomically.

Layout of a run directory::

    DIR/config.yaml    resolved config + command + package versions + git commit (written first)
    DIR/results.json   {"experiment": str, "rows": [{...}, ...], "paper": {...}}  (written last)
    DIR/*.png, *.csv   artifacts

``results.json`` appears only when the run completed. An existing one is never overwritten unless
the caller passes ``force=True`` (the CLI's ``--force``).
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

from posenoise._io import atomic_write_bytes, atomic_write_text
from posenoise.config import Config, config_to_dict
from posenoise.errors import PosenoiseError

__all__ = ["RunError", "RunDir", "open_run", "atomic_csv", "environment_info", "to_jsonable"]

# Versions recorded in config.yaml (read from package metadata: nothing heavy is imported).
_PACKAGES = ("posenoise", "numpy", "scipy", "torch", "torchvision", "open3d-cpu", "opencv-python-headless",
             "gtsam", "filterpy", "matplotlib", "evo")


class RunError(PosenoiseError):
    """An output directory that cannot be used (not a directory, or results that would be overwritten)."""


def _git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if out.returncode != 0:
        return "unknown"
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def environment_info() -> dict[str, Any]:
    """Python, platform, installed versions of the packages posenoise uses, and the git commit."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": versions,
        "git_commit": _git_commit(),
    }


def to_jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, paths and non-finite floats to JSON-ready values (nan -> None)."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


@dataclass(frozen=True)
class RunDir:
    """An output directory opened by :func:`open_run`."""

    path: Path
    experiment: str

    def artifact(self, name: str) -> Path:
        """Path of an artifact file inside the run directory (write it with the ``write_*`` methods)."""
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise RunError(f"artifact names must be relative and stay inside {self.path}. Got {name!r}")
        return self.path / name

    def write_text(self, name: str, text: str) -> Path:
        return atomic_write_text(self.artifact(name), text)

    def write_bytes(self, name: str, data: bytes) -> Path:
        return atomic_write_bytes(self.artifact(name), data)

    def write_csv(self, name: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
        lines = [",".join(header)] + [",".join(_csv_cell(v) for v in row) for row in rows]
        return self.write_text(name, "\n".join(lines) + "\n")

    def write_results(self, rows: Sequence[Mapping[str, Any]], *, paper: Mapping[str, Any] | None = None,
                      **extra: Any) -> Path:
        """Write ``results.json`` = ``{"experiment", "rows", "paper"?, **extra}`` atomically."""
        doc: dict[str, Any] = {"experiment": self.experiment, "rows": list(rows)}
        if paper is not None:
            doc["paper"] = paper
        doc.update(extra)
        text = json.dumps(to_jsonable(doc), indent=2, allow_nan=False)
        return atomic_write_text(self.path / "results.json", text + "\n")


def atomic_csv(path: str | os.PathLike, rows: Sequence[Mapping[str, Any]]) -> Path:
    """Write ``rows`` (dicts; the header is the union of their keys, in first-seen order) as CSV, atomically."""
    header: list[str] = []
    for row in rows:
        header += [k for k in row if k not in header]
    lines = [",".join(header)] + [",".join(_csv_cell(row.get(k, "")) for k in header) for row in rows]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _csv_cell(value: Any) -> str:
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    text = str(value)
    return f'"{text}"' if ("," in text or '"' in text) else text


def open_run(out: str | os.PathLike, *, experiment: str, config: Config | None = None,
             command: Sequence[str] | None = None, force: bool = False, **params: Any) -> RunDir:
    """Create (or reuse) ``out`` and write its ``config.yaml``.

    Args:
        out: the output directory; created with its parents.
        experiment: the experiment's name, stored in both files.
        config: the resolved configuration (omitted for commands that take none).
        command: the command line (default ``sys.argv``).
        force: overwrite the results of a previous run in ``out``.
        **params: the command's own parameters, stored under ``params``.

    Raises:
        RunError: ``out`` is a file, or holds a ``results.json`` and ``force`` is false.
    """
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise RunError(f"{path}: exists and is not a directory", param="out")
    if (path / "results.json").exists() and not force:
        raise RunError(f"{path}: holds the results of an earlier run; pass `force` to overwrite them "
                       f"or choose another directory", param="out")
    path.mkdir(parents=True, exist_ok=True)
    # A forced re-run first removes the old results, so a crash never leaves them beside the new config.
    (path / "results.json").unlink(missing_ok=True)
    doc = {
        "experiment": experiment,
        "command": list(sys.argv if command is None else command),
        "params": to_jsonable(params),
        "config": config_to_dict(config) if config is not None else None,
        "environment": environment_info(),
    }
    atomic_write_text(path / "config.yaml", yaml.safe_dump(doc, sort_keys=False))
    return RunDir(path, experiment)
