"""Resumable stages: the machinery behind ``posenoise reproduce`` and ``posenoise experiment``.

A stage is a directory under a root and a function that fills it. When the function returns, the
stage writes ``stage.json`` last (atomically): its name, the key it was run with, the time it took
and a manifest of every file it made (size and SHA-256; caches under ``frames/`` excluded). A stage
counts as complete only if ``stage.json`` reads, its key matches the key asked for now, and every
file of the manifest is still there with the same size and hash. Anything else (a kill in the
middle, a truncated or edited file, another configuration, a changed input) removes the directory
and runs the stage again; the reason is reported.

A stage's key is its own parameters, the package version, and the digests of the stages it reads
(``deps``): a redone input whose bytes changed invalidates everything downstream, an identical one
does not. Code changes between releases are not tracked (only the version).

A study can outlive the machine it runs on. Its **record** is every complete stage without its
weights (:data:`WEIGHTS_SUFFIXES`: models and training checkpoints, ``*.pt``, and the shards of a
stored pair folder, ``*.h5``; large, rebuilt from their stage's key, never kept in git) and the
files outside the stages (reports, summaries): :func:`export_record` copies it out,
:func:`import_record` brings it into a fresh run directory, and :meth:`StageRunner.check` with
``record=True`` accepts a stage whose weights are gone. A stage whose weights are needed again is
rebuilt beside its record (``[restore]``): when the rebuilt weights are the recorded bytes (the same
code on the same kind of machine: the trainers own their generators), they join the record and
what was built on the stage stays valid; otherwise the new run replaces the record, and what was
built on it is redone.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import signal
import socket
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterator, Sequence

from posenoise._io import atomic_write_text
from posenoise.datasets.jobs import make_scenes, make_tours
from posenoise.errors import PosenoiseError
from posenoise.runs import to_jsonable

__all__ = ["StageError", "StageBusy", "StageRunner", "runner_for", "LOCKS_DIR", "STAGE_FILE", "STARTED_FILE", "FAULT_ENV", "WEIGHTS_SUFFIXES", "export_record",
           "import_record", "house_stages", "read_stage"]

STAGE_FILE = "stage.json"
STARTED_FILE = "stage.started.json"  # a stage's key, written when it starts (a resumable one continues under it)
STAGE_VERSION = 1
FAULT_ENV = "POSENOISE_FAULT_AFTER"  # a stage name: SIGKILL the process after its work, before stage.json
_SKIP_DIRS = ("frames",)  # render caches: not outputs
_EVENTS_DIRS = {"tensorboard"}  # trainers' TensorBoard events (host- and time-stamped): for viewing, not outputs
WEIGHTS_SUFFIXES = (".pt", ".h5")  # models and checkpoints, pair-folder shards: left out of a record
LOCKS_DIR = ".locks"  # one lock file per stage being run: ROOT/.locks/<stage, / as -->.lock


def read_stage(directory: str | os.PathLike) -> dict | None:
    """The ``stage.json`` of a finished stage in ``directory``; None when it is missing, unreadable or
    of another format version."""
    try:
        doc = json.loads((Path(directory) / STAGE_FILE).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("version") == STAGE_VERSION else None


class StageError(PosenoiseError):
    """A stage root that is not a directory, or a dependency that has not run."""


class StageBusy(StageError):
    """Another process holds the stage (its lock), and this runner does not wait."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest(directory: Path) -> dict[str, list]:
    files = {}
    for p in sorted(directory.rglob("*")):
        rel = p.relative_to(directory)
        if (not p.is_file() or rel.parts[0] in _SKIP_DIRS or rel.as_posix() == STAGE_FILE or p.name.startswith(".tmp")
                or _EVENTS_DIRS & set(rel.parts[:-1])):
            continue
        files[rel.as_posix()] = [p.stat().st_size, _sha256(p)]
    return files


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(to_jsonable(obj), sort_keys=True).encode()).hexdigest()


@dataclass
class StageRunner:
    """Runs stages under ``root`` (module docstring); ``log`` receives one line per event."""

    root: Path
    log: Callable[[str], None] = print
    timings: dict[str, dict[str, Any]] = field(default_factory=dict)
    busy: str = "fail"  # a stage another process holds: "fail" (StageBusy, naming it) or "wait" for it
    poll_s: float = 0.5
    # where the stages compute, when not on the CPU ("cuda:bfloat16", ...: runner_for(cfg)): part of every
    # stage's key, so a GPU run neither reuses nor replaces what the CPU computed (nor the reverse); the
    # CPU adds nothing, so the keys of the records made before devices existed still hold
    where: str = ""
    concurrent: ClassVar[bool] = False  # run() returns before the stage is done (an executor elsewhere)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        if self.root.exists() and not self.root.is_dir():
            raise StageError(f"{self.root}: exists and is not a directory", param="out")
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, name: str) -> Path:
        return self.root / name

    def digest(self, name: str) -> str:
        """The digest of a complete stage's outputs (its manifest)."""
        doc = self._read(self.path(name))
        if doc is None:
            raise StageError(f"stage {name!r} has not run (no {self.path(name) / STAGE_FILE})")
        return _digest(doc["files"])

    @staticmethod
    def _read(directory: Path) -> dict | None:
        return read_stage(directory)

    @staticmethod
    def _started(directory: Path) -> str | None:
        try:
            return json.loads((directory / STARTED_FILE).read_text()).get("key_hash")
        except (OSError, ValueError, AttributeError):
            return None

    def _full_key(self, name: str, key: Any, deps: Sequence[str]) -> dict[str, Any]:
        from posenoise import __version__

        full = {"stage": name, "version": __version__, "key": key, "deps": {d: self.digest(d) for d in deps}}
        return {**full, "where": self.where} if self.where else full

    def key_hash(self, name: str, key: Any = None, deps: Sequence[str] = ()) -> str:
        """The hash :meth:`run` files stage ``name`` under: its key, the version, its inputs' digests."""
        return _digest(self._full_key(name, key, deps))

    def complete(self, name: str, key: Any = None, deps: Sequence[str] = (), *, record: bool = False) -> bool:
        """Whether stage ``name`` is complete under ``key`` and ``deps`` (with ``record``: its record
        is, its weights may be gone); a dependency that has not run makes it incomplete."""
        try:
            return self.check(name, self.key_hash(name, key, deps), record=record) is None
        except StageError:
            return False

    def check(self, name: str, key_hash: str, *, record: bool = False) -> str | None:
        """None if stage ``name`` is complete under ``key_hash``; else why not. With ``record``, a
        missing weights file (:data:`WEIGHTS_SUFFIXES`) does not count: the stage's record is complete."""
        d = self.path(name)
        if not d.exists():
            return "not run yet"
        doc = self._read(d)
        if doc is None:
            return "incomplete (no valid stage.json: interrupted?)"
        if doc.get("key_hash") != key_hash:
            return "its configuration or inputs changed"
        files = doc.get("files")
        if not isinstance(files, dict) or not files:
            return "its manifest is empty"
        for rel, (size, sha) in files.items():
            p = d / rel
            if not p.is_file():
                if record and rel.endswith(WEIGHTS_SUFFIXES):
                    continue
                return f"{rel} is missing"
            if p.stat().st_size != size:
                return f"{rel} is truncated or changed ({p.stat().st_size} bytes, {size} expected)"
            if _sha256(p) != sha:
                return f"{rel} changed since the stage ran"
        return None

    def note_finished(self, name: str) -> None:
        """Put finished stage ``name`` (run by another process) into :attr:`timings`, as a skip does."""
        doc = self._read(self.path(name))
        if doc is not None and name not in self.timings:
            self.timings[name] = {"seconds": doc.get("seconds"), "skipped": True}

    def adopt(self, name: str, source: str | os.PathLike) -> Path:
        """Copy an outside directory (e.g. ``tours make`` output) in as stage ``name``; it is copied
        again when any of its files changes (size or modification time)."""
        src = Path(source).resolve()
        if not src.is_dir():
            raise StageError(f"{source}: no such directory")
        listing = sorted((p.relative_to(src).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
                         for p in src.rglob("*") if p.is_file() and p.relative_to(src).parts[0] not in _SKIP_DIRS)
        return self.run(name, lambda d: shutil.copytree(src, d, dirs_exist_ok=True,
                                                        ignore=shutil.ignore_patterns(*_SKIP_DIRS, STAGE_FILE,
                                                                                      LOCKS_DIR)),
                        key={"source": str(src), "files": _digest(listing)})

    def done(self, name: str) -> Path:
        """Stage ``name``'s directory, once what runs it has finished: at once here (:meth:`run` returns
        when it is done); an executor that runs stages elsewhere waits for it
        (:class:`posenoise.robustness.executors.RayRunner`). Read a stage's outputs after this."""
        return self.path(name)

    def wait_all(self) -> None:
        """Wait for every stage declared (nothing to wait for here)."""

    def finish(self) -> None:
        """Wait for every stage declared and release what ran them (nothing here)."""

    def abort(self) -> None:
        """Stop what runs the stages declared, after a failure (nothing here)."""

    def run(self, name: str, fn: Callable[[Path], Any], *, key: Any = None, deps: Sequence[str] = (),
            resumable: bool = False, gpu: bool = False) -> Path:
        """Run stage ``name`` unless it is complete under ``key`` and ``deps``; returns its directory.
        ``gpu``: the stage trains on ``runtime.device`` (an executor gives it a GPU when that is CUDA).

        With ``resumable``, an interrupted stage started under the same key keeps its directory and
        ``fn`` runs again in it (a trainer continues from its checkpoint there).

        A stage to run is first claimed (:meth:`claim`): two processes on one directory (two shells,
        a retried Ray task beside its first attempt) never run one stage at once; the second waits
        and then finds it complete, or (``busy="fail"``) raises :class:`StageBusy` naming the holder."""
        full = self._full_key(name, key, deps)
        key_hash = _digest(full)
        if self._skip(name, key_hash):
            return self.path(name)
        with self.claim(name):
            if self._skip(name, key_hash):  # finished by the process that held it
                return self.path(name)
            return self._run_claimed(name, fn, full, key_hash, resumable)

    def _skip(self, name: str, key_hash: str) -> bool:
        doc = self._read(self.path(name)) if self.check(name, key_hash) is None else None
        if doc is not None:
            self.log(f"[skip] {name}: complete ({doc.get('seconds', 0):.0f} s when it ran)")
            self.timings[name] = {"seconds": doc.get("seconds"), "skipped": True}
        return doc is not None

    def _lock_path(self, name: str) -> Path:
        return self.root / LOCKS_DIR / (urllib.parse.quote(name, safe="") + ".lock")  # one file per name

    @contextlib.contextmanager
    def claim(self, name: str) -> Iterator[None]:
        """Hold stage ``name``'s lock inside (an exclusive POSIX lock on ``ROOT/.locks/<name>.lock``:
        released by the kernel when the holder exits, even killed, so no lock outlives its process;
        it works across the hosts of a shared file system that supports POSIX locks, as NFS does).
        The file names the holder (host, pid, since), for the message of a process that finds it held."""
        path = self._lock_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            while True:
                try:
                    fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except OSError as exc:
                    if exc.errno not in (errno.EACCES, errno.EAGAIN):  # not "held": no POSIX locks here
                        raise StageError(f"{path}: cannot take a lock ({os.strerror(exc.errno)}); the output "
                                         "directory needs a file system with POSIX locks (local, or NFS with "
                                         "its lock service)") from None
                    holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
                    if self.busy != "wait":
                        raise StageBusy(f"stage {name!r} is being run by {holder} ({path}); wait for that run "
                                        "to finish, or stop it") from None
                    time.sleep(self.poll_s)
            me = f"{socket.gethostname()} pid {os.getpid()} since {time.strftime('%Y-%m-%dT%H:%M:%S')}"
            os.ftruncate(fd, 0)
            os.pwrite(fd, me.encode(), 0)
            yield
        finally:
            os.close(fd)  # releases the lock (the file stays: unlinking it would race a waiting claimant)

    def _run_claimed(self, name: str, fn: Callable[[Path], Any], full: dict, key_hash: str, resumable: bool) -> Path:
        d = self.path(name)
        reason = self.check(name, key_hash)
        record = self._read(d) if self.check(name, key_hash, record=True) is None else None
        work = d.parent / f".restore-{d.name}" if record is not None else d  # weights rebuilt beside the record
        if resumable and self._started(work) == key_hash and self._read(work) is None:
            self.log(f"[resume] {name}: interrupted; continuing in {work}")
        else:
            if record is not None:
                self.log(f"[restore] {name}: {reason}; rebuilding its weights")
                shutil.rmtree(work, ignore_errors=True)
            elif d.exists():
                self.log(f"[redo] {name}: {reason}")
                shutil.rmtree(d)
            else:
                self.log(f"[run ] {name}")
            work.mkdir(parents=True)
            # marks the directory as a stage (unfinished until stage.json): a record leaves it out
            atomic_write_text(work / STARTED_FILE, json.dumps({"key_hash": key_hash, "resumable": resumable}) + "\n")
        t0 = time.perf_counter()
        fn(work)
        (work / STARTED_FILE).unlink(missing_ok=True)
        seconds = time.perf_counter() - t0
        if os.environ.get(FAULT_ENV) == name:  # fault injection for the resume tests
            os.kill(os.getpid(), signal.SIGKILL)
        files = _manifest(work)
        if not files:
            raise StageError(f"stage {name!r} wrote no files into {work}")
        if record is not None:
            weights = {rel: v for rel, v in record["files"].items() if rel.endswith(WEIGHTS_SUFFIXES)}
            if all(files.get(rel) == list(v) for rel, v in weights.items()):
                # the same bytes: the stage is the recorded one again (its record, with its times, stays)
                for rel in weights:  # a subfolder (a pair folder's action) may hold only weights
                    (d / rel).parent.mkdir(parents=True, exist_ok=True)
                    os.replace(work / rel, d / rel)
                shutil.rmtree(work)
                self.log(f"[done] {name}: weights rebuilt in {seconds:.1f} s, identical to the record")
                self.timings[name] = {"seconds": round(seconds, 2), "skipped": False, "restored": True}
                return d
            self.log(f"[redo] {name}: the rebuilt weights differ from the record; it replaces the record")
            shutil.rmtree(d)
            os.replace(work, d)
        doc = {"version": STAGE_VERSION, "stage": name, "key_hash": key_hash, "key": to_jsonable(full),
               "seconds": round(seconds, 2), "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "files": files}
        atomic_write_text(d / STAGE_FILE, json.dumps(doc, indent=1) + "\n")
        self.log(f"[done] {name}: {seconds:.1f} s")
        self.timings[name] = {"seconds": round(seconds, 2), "skipped": False}
        return d


def runner_for(root: str | os.PathLike, device: str, **kw: Any) -> StageRunner:
    """A :class:`StageRunner` for a study whose models train on ``device`` (``runtime.device``): on the
    CPU its keys are the CPU's; on CUDA they carry the device type and precision (``where``)."""
    from posenoise.devices import Precision, resolve_device

    dev = resolve_device(device)
    where = "" if dev.type == "cpu" else f"{dev.type}:{Precision(dev).describe()}"
    return StageRunner(Path(root), where=where, **kw)


def _stage_dirs(root: Path) -> dict[Path, dict | None]:
    """Every stage directory under ``root`` (one holding stage.json or stage.started.json) and its
    stage.json (None when the stage is unfinished)."""
    def visible(p: Path) -> bool:  # not a weights rebuild in progress (.restore-*)
        return not any(x.startswith(".") for x in p.relative_to(root).parts)

    found = {p.parent: None for p in root.rglob(STARTED_FILE) if visible(p)}
    found.update({p.parent: StageRunner._read(p.parent) for p in root.rglob(STAGE_FILE) if visible(p)})
    return found


def _record_files(root: Path) -> list[Path]:
    """The record under ``root`` (module docstring): the manifest files of each complete stage but its
    weights, with its stage.json, and every file outside the stages but weights and render caches."""
    stages = _stage_dirs(root)
    out: list[Path] = []
    for d, doc in stages.items():
        if doc is not None and isinstance(doc.get("files"), dict):
            out += [d / STAGE_FILE] + [d / rel for rel in doc["files"]
                                       if not rel.endswith(WEIGHTS_SUFFIXES) and (d / rel).is_file()]
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        if (p.is_file() and not p.name.endswith(WEIGHTS_SUFFIXES) and not any(x.startswith(".") for x in rel.parts)
                and not set(rel.parts[:-1]) & {*_SKIP_DIRS, *_EVENTS_DIRS, "cache"}
                and not any(parent in stages for parent in p.parents)):
            out.append(p)
    return sorted(out)


def _apart(root: Path, record: Path) -> None:
    if record.exists() and not record.is_dir():
        raise StageError(f"{record}: exists and is not a directory", param="record")
    if record == root or root in record.parents or record in root.parents:
        raise StageError(f"{record}: a record lies beside the run directory {root}, not in it or around it",
                         param="record")


def export_record(root: str | os.PathLike, dest: str | os.PathLike) -> list[str]:
    """Copy the record of the run under ``root`` (module docstring) to ``dest``, replacing what
    ``dest`` held of each stage exported (an unfinished stage is not exported); returns the files
    copied, relative to ``root``."""
    root, dest = Path(root).resolve(), Path(dest).resolve()
    if not root.is_dir():
        raise StageError(f"{root}: no such run directory")
    _apart(root, dest)
    files = _record_files(root)
    for d, doc in _stage_dirs(root).items():
        if doc is not None and (dest / d.relative_to(root)).is_dir():
            shutil.rmtree(dest / d.relative_to(root))
    for p in files:
        target = dest / p.relative_to(root)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(p, target)
    return [p.relative_to(root).as_posix() for p in files]


def import_record(src: str | os.PathLike, root: str | os.PathLike) -> list[str]:
    """Bring the record under ``src`` into the run directory ``root``: each stage of ``src`` that is
    not finished in ``root`` (an unfinished copy in ``root`` is replaced), and the files outside the
    stages that ``root`` lacks; nothing ``root`` has finished is overwritten. Returns the files
    copied, relative to ``src``."""
    src, root = Path(src).resolve(), Path(root).resolve()
    _apart(root, src)
    if not src.exists():
        return []
    if root.exists() and not root.is_dir():
        raise StageError(f"{root}: exists and is not a directory", param="out")
    have = _stage_dirs(root) if root.is_dir() else {}
    stages = _stage_dirs(src)
    take = {d for d, doc in stages.items() if doc is not None and have.get(root / d.relative_to(src)) is None}
    copied = []
    with contextlib.ExitStack() as held:  # an unfinished stage is replaced under its lock: never one that runs
        for d in sorted(take):
            target = root / d.relative_to(src)
            if target.exists():
                held.enter_context(StageRunner(root, log=lambda line: None).claim(target.relative_to(root).as_posix()))
                shutil.rmtree(target)
        for p in _record_files(src):
            rel = p.relative_to(src)
            stage = next((d for d in p.parents if d in stages), None)
            if (stage is not None and stage not in take) or (stage is None and (root / rel).exists()):
                continue
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, root / rel)
            copied.append(rel.as_posix())
    return copied


def house_stages(runner: StageRunner, *, train_houses: int, test_houses: int, short_tours: int, spec: str, seed: int,
                 progress: bool = False) -> tuple[str, str]:
    """The studies' generated data as stages: ``train_houses`` training and ``test_houses`` held-out
    houses (house seeds ``seed + 100`` and ``seed + 200``, so the two sets never share a house) and
    their tours with ``short_tours`` short tours each; returns the two tours stages."""
    for split, count, s in (("train", train_houses, seed + 100), ("test", test_houses, seed + 200)):
        runner.run(f"data/scenes_{split}", lambda d, c=count, s=s: make_scenes(c, s, d, force=True, progress=progress),
                   key={"count": count, "seed": s})
        runner.run(f"data/tours_{split}", lambda d, sp=split: make_tours(
            runner.path(f"data/scenes_{sp}"), d, spec=spec, seed=seed, short_count=short_tours, force=True,
            progress=progress), key={"spec": spec, "seed": seed, "short_tours": short_tours},
            deps=[f"data/scenes_{split}"])
    return "data/tours_train", "data/tours_test"
