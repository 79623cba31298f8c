"""Pair folders: VO observation pairs rendered once into HDF5 shards (PointNav-VO stores HDF5).

Layout of one folder (one action, one split)::

    DIR/manifest.json       {"format": "posenoise.vo_pair_folder", "version": 1, "action", "spec",
                             "image_hw": [H, W], "num_pairs", "shard_size", "source": {...},
                             "shards": [{"file": "shard-00000.h5", "count", "bytes", "sha256"}, ...]}
    DIR/shard-00000.h5      rgb_t, rgb_tp1 (n, H, W, 3) uint8; depth_t, depth_tp1 (n, H, W) float32 m;
                            pose_t, pose_tp1 (n, 3) float64; action (n,) int64; collided (n,) bool;
                            scene (n,) int64  (one HDF5 chunk per sample: random access is one read)

Writing is atomic per file (temporary name + rename) and the manifest comes last, so a folder with
a manifest is complete. Reading (:class:`PairFolderDataset`) checks the manifest, that every shard
exists with its recorded size (at construction: catches a missing or truncated shard before any
training starts) and its sha256 when a process first opens it (catches any other corruption); every
failure is a :class:`VOPairsError` naming the file. Samples are the same ``(x, target, action)`` as
:class:`posenoise.datasets.vo_pairs.VOPairDataset`'s, bit for bit (a test checks it).

``posenoise vo pairs --profile P --out DIR`` writes ``DIR/{train,val}/{forward,left,right}``; ``vo
train --pairs DIR`` trains from them instead of rendering.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from posenoise._io import atomic_write_text
from posenoise.datasets.vo_pairs import VOPairDataset, VOPairsError, pair_input, pair_inputs, parse_vo_action
from posenoise.geometry import between

__all__ = ["FOLDER_FORMAT", "FOLDER_VERSION", "write_pair_folder", "PairFolderDataset"]

FOLDER_FORMAT = "posenoise.vo_pair_folder"
FOLDER_VERSION = 1
_FIELDS = ("rgb_t", "depth_t", "rgb_tp1", "depth_tp1", "pose_t", "pose_tp1", "action", "collided", "scene")


def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover - h5py is a dependency; this guards a broken install
        raise VOPairsError("pair folders need h5py (pip install h5py==3.16.0)") from None
    return h5py


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_pair_folder(dataset: VOPairDataset, path: str | os.PathLike, *, shard_size: int = 1024,
                      source: dict[str, Any] | None = None, progress=None) -> Path:
    """Render every pair of ``dataset`` once into ``path`` (see the module docstring).

    Args:
        dataset: the pairs (its sensor-noise models, if any, are applied as when reading it).
        path: the folder; must not hold a manifest already.
        shard_size: pairs per shard file.
        source: JSON-ready description stored in the manifest (seed, houses...).
        progress: optional callable ``progress(n)`` called after each pair.

    Raises:
        VOPairsError: ``path`` already holds a pair folder, or a bad ``shard_size``.
    """
    h5py = _h5py()
    if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
        raise VOPairsError(f"shard_size must be a positive integer. Got {shard_size!r}")
    root = Path(path)
    if (root / "manifest.json").exists():
        raise VOPairsError(f"{root}: already holds a pair folder (manifest.json); choose another directory")
    root.mkdir(parents=True, exist_ok=True)
    n, (h, w) = len(dataset), dataset.image_hw
    p = dataset.pairs
    shards = []
    for k, start in enumerate(range(0, n, shard_size)):
        stop = min(start + shard_size, n)
        m = stop - start
        name = f"shard-{k:05d}.h5"
        tmp = root / f".{name}.tmp{os.getpid()}"
        try:
            with h5py.File(tmp, "w") as f:
                for key, arr in (("pose_t", p.pose_t), ("pose_tp1", p.pose_tp1), ("action", p.action),
                                 ("collided", p.collided), ("scene", p.scene)):
                    f.create_dataset(key, data=arr[start:stop])
                rgb = {s: f.create_dataset(f"rgb_{s}", (m, h, w, 3), dtype="u1", chunks=(1, h, w, 3)) for s in ("t", "tp1")}
                dep = {s: f.create_dataset(f"depth_{s}", (m, h, w), dtype="f4", chunks=(1, h, w)) for s in ("t", "tp1")}
                for j in range(m):
                    # the raw frames of the pair, sensor noise included: pair_input() of them is the sample
                    rgb["t"][j], dep["t"][j], rgb["tp1"][j], dep["tp1"][j] = dataset.frames(start + j)
                    if progress is not None:
                        progress(1)
            os.replace(tmp, root / name)
        finally:
            if tmp.exists():
                tmp.unlink()
        shards.append({"file": name, "count": m, "bytes": (root / name).stat().st_size,
                       "sha256": _sha256(root / name)})
    manifest = {"format": FOLDER_FORMAT, "version": FOLDER_VERSION, "action": dataset.action,
                "spec": dataset.spec.name, "image_hw": [h, w], "num_pairs": n, "shard_size": shard_size,
                "source": source or {}, "shards": shards}
    atomic_write_text(root / "manifest.json", json.dumps(manifest, indent=1) + "\n")
    return root


class PairFolderDataset(Dataset):
    """The pairs of a folder written by :func:`write_pair_folder`: items as ``VOPairDataset``'s.

    Args:
        path: the folder.
        action: if given, the folder must hold pairs of this action.

    Raises:
        VOPairsError: no folder or manifest, another format or version, a missing or truncated
            shard (at construction) or a shard whose sha256 differs (when first read); each names
            the file.
    """

    def __init__(self, path: str | os.PathLike, *, action: str | None = None) -> None:
        self.path = Path(path)
        mpath = self.path / "manifest.json"
        if not mpath.is_file():
            raise VOPairsError(f"{self.path}: not a pair folder (no manifest.json); write one with 'posenoise vo pairs'")
        try:
            m = json.loads(mpath.read_text(encoding="utf-8"))
            fmt, version = m.get("format"), m.get("version")
        except (OSError, ValueError, AttributeError) as exc:
            raise VOPairsError(f"{mpath}: unreadable manifest ({exc})") from None
        if fmt != FOLDER_FORMAT:
            raise VOPairsError(f"{mpath}: not a posenoise pair-folder manifest (format {fmt!r})")
        if version != FOLDER_VERSION:
            raise VOPairsError(f"{mpath}: pair-folder version {version!r}; this posenoise reads version {FOLDER_VERSION}")
        try:
            self.action = str(m["action"])
            self.spec_name = str(m["spec"])
            self.image_hw = (int(m["image_hw"][0]), int(m["image_hw"][1]))
            self.num_pairs = int(m["num_pairs"])
            self.source = dict(m.get("source") or {})  # what the writer recorded of the pairs' making
            self.shards = [(str(s["file"]), int(s["count"]), int(s["bytes"]), str(s["sha256"])) for s in m["shards"]]
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise VOPairsError(f"{mpath}: incomplete manifest ({type(exc).__name__}: {exc})") from None
        if action is not None and parse_vo_action(action) != self.action:
            raise VOPairsError(f"{self.path}: holds {self.action!r} pairs, expected {parse_vo_action(action)!r}")
        if sum(c for _, c, _, _ in self.shards) != self.num_pairs:
            raise VOPairsError(f"{mpath}: the shard counts do not add up to num_pairs = {self.num_pairs}")
        for name, _, size, _ in self.shards:
            f = self.path / name
            if not f.is_file():
                raise VOPairsError(f"{f}: shard missing from the pair folder (rewrite the folder with 'posenoise vo pairs')")
            if f.stat().st_size != size:
                raise VOPairsError(f"{f}: shard is {f.stat().st_size} bytes, the manifest says {size} "
                                   f"(truncated or replaced; rewrite the folder)")
        self._starts = np.cumsum([0] + [c for _, c, _, _ in self.shards])
        self._handles: dict[int, Any] = {}
        self._pid = os.getpid()
        self.delta, self.actions = self._read_targets()

    def _read_targets(self) -> tuple[np.ndarray, np.ndarray]:
        deltas, actions = [], []
        for k in range(len(self.shards)):
            f = self._open(k)
            deltas.append(between(f["pose_t"][()], f["pose_tp1"][()]))
            actions.append(f["action"][()])
        return np.concatenate(deltas), np.concatenate(actions).astype(np.int64)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_handles"] = {}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._pid = os.getpid()

    def _open(self, k: int):
        if self._pid != os.getpid():
            self._handles, self._pid = {}, os.getpid()
        f = self._handles.get(k)
        if f is None:
            name, _, _, digest = self.shards[k]
            path = self.path / name
            if _sha256(path) != digest:
                raise VOPairsError(f"{path}: shard is corrupt (sha256 differs from the manifest); rewrite the folder")
            try:
                f = _h5py().File(path, "r")
                missing = [key for key in _FIELDS if key not in f]
            except OSError as exc:
                raise VOPairsError(f"{path}: unreadable HDF5 shard ({exc})") from None
            if missing:
                raise VOPairsError(f"{path}: shard lacks {', '.join(missing)}")
            self._handles[k] = f
        return f

    def __len__(self) -> int:
        return self.num_pairs

    def _row(self, index) -> tuple[int, int, int]:
        n = self.num_pairs
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not -n <= index < n:
            raise IndexError(f"index {index!r} out of range for {n} pairs")
        i = int(index) % n
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        return i, k, i - int(self._starts[k])

    def _frames(self, k: int, j: int) -> tuple[np.ndarray, ...]:
        f = self._open(k)
        return f["rgb_t"][j], f["depth_t"][j], f["rgb_tp1"][j], f["depth_tp1"][j]

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, int]:
        i, k, j = self._row(index)
        x = pair_input(*self._frames(k, j))
        return torch.from_numpy(x), torch.from_numpy(self.delta[i].astype(np.float32)), int(self.actions[i])

    def batch(self, indices) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Items ``indices`` stacked (as :meth:`VOPairDataset.batch`)."""
        rows = [self._row(i) for i in np.asarray(indices).reshape(-1).tolist()]
        frames = [self._frames(k, j) for _, k, j in rows]
        x = pair_inputs(*(np.stack([f[c] for f in frames]) for c in range(4)))
        i = np.array([r[0] for r in rows], dtype=np.int64)
        return (torch.from_numpy(x), torch.from_numpy(self.delta[i].astype(np.float32)),
                torch.from_numpy(self.actions[i]))
