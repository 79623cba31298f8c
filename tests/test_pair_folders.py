"""Pair folders: HDF5 shards give back the rendered samples bit for bit; a missing, truncated or
corrupt shard is a clear error naming the file."""

from __future__ import annotations

import json
import pickle

import pytest
import torch

from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.pair_folders import PairFolderDataset, write_pair_folder
from posenoise.datasets.vo_pairs import VOPairDataset, VOPairsError
from posenoise.noise.sensors import rgb_noise_model


@pytest.fixture(scope="module")
def dataset():
    scenes = [generate_house(s, num_rooms=3, scene_id=f"pf_{s}") for s in (3, 4)]
    grids = [build_navgrid(s) for s in scenes]
    return VOPairDataset(scenes, action="left", spec="emqa", num_pairs=7, image_hw=(32, 40), seed=3, grids=grids)


@pytest.fixture()
def folder(dataset, tmp_path):
    return write_pair_folder(dataset, tmp_path / "left", shard_size=3, source={"seed": 3})


def test_round_trip_is_bit_exact(dataset, folder):
    ds = PairFolderDataset(folder, action="turn_left")
    assert len(ds) == 7 and ds.image_hw == (32, 40) and ds.action == "left"
    assert len(ds.shards) == 3  # 3 + 3 + 1
    for i in range(7):
        x, t, a = ds[i]
        x0, t0, a0 = dataset[i]
        assert torch.equal(x, x0) and torch.equal(t, t0) and a == a0 == 2
    assert torch.equal(ds[-1][0], dataset[6][0])
    xb, tb, ab = ds.batch([6, 0, 3])
    xr, tr, ar = dataset.batch([6, 0, 3])
    assert torch.equal(xb, xr) and torch.equal(tb, tr) and torch.equal(ab, ar)
    assert torch.equal(xb[1], dataset[0][0]) and ab.tolist() == [2, 2, 2]
    with pytest.raises(IndexError):
        ds[7]
    again = pickle.loads(pickle.dumps(ds))  # workers get no open files
    assert again._handles == {} and torch.equal(again[4][0], dataset[4][0])


def test_sensor_noise_is_stored_as_rendered(dataset, tmp_path):
    noisy = VOPairDataset(dataset.scenes, action="left", spec="emqa", num_pairs=3, image_hw=(32, 40), seed=3,
                          rgb_noise=rgb_noise_model("gaussian"))
    ds = PairFolderDataset(write_pair_folder(noisy, tmp_path / "noisy"))
    for i in range(3):
        assert torch.equal(ds[i][0], noisy[i][0])


def test_existing_folder_is_not_overwritten(dataset, folder):
    before = (folder / "manifest.json").read_bytes()
    with pytest.raises(VOPairsError, match="already holds"):
        write_pair_folder(dataset, folder)
    assert (folder / "manifest.json").read_bytes() == before


def test_missing_shard_names_the_file(folder):
    (folder / "shard-00001.h5").unlink()
    with pytest.raises(VOPairsError, match=r"shard-00001\.h5: shard missing"):
        PairFolderDataset(folder)


def test_truncated_shard_names_the_file(folder):
    p = folder / "shard-00002.h5"
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(VOPairsError, match=r"shard-00002\.h5: shard is \d+ bytes"):
        PairFolderDataset(folder)


def test_corrupt_shard_names_the_file(folder):
    p = folder / "shard-00000.h5"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one flipped byte
    p.write_bytes(bytes(data))
    with pytest.raises(VOPairsError, match=r"shard-00000\.h5: shard is corrupt"):
        PairFolderDataset(folder)


def test_bad_manifests(folder, tmp_path):
    with pytest.raises(VOPairsError, match="no manifest.json"):
        PairFolderDataset(tmp_path / "nowhere")
    m = json.loads((folder / "manifest.json").read_text())
    with pytest.raises(VOPairsError, match="holds 'left' pairs"):
        PairFolderDataset(folder, action="forward")
    m["version"] = 99
    (folder / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(VOPairsError, match="version 99"):
        PairFolderDataset(folder)
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(VOPairsError, match="manifest.json: unreadable"):
        PairFolderDataset(folder)
