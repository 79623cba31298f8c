"""Pair folders through a DataLoader: training with worker processes gives the weights of training in the
main process; workers without a pair folder, or a bad count, are one-line errors."""

from __future__ import annotations

import pytest
import torch

from posenoise.cli import main
from posenoise.vo.checkpoints import MODEL_FORMAT, load_archive

COMMON = ["--profile", "smoke", "--set", "vo.train_pairs_per_action=20", "--set", "vo.val_pairs_per_action=6",
          "--set", "vo.epochs=2", "--quiet"]


def _weights(path):
    return load_archive(path, fmt=MODEL_FORMAT, version=1, what="model")["state_dict"]


def test_workers_give_the_weights_of_the_main_process(tmp_path, capsys):
    assert main(["vo", "pairs", "--actions", "left,right", "--shard-size", "7", *COMMON,
                 "--out", str(tmp_path / "pairs")]) == 0
    for n in (0, 2):
        assert main(["vo", "train", "--action", "left", "--pairs", str(tmp_path / "pairs"), "--workers", str(n),
                     "--augment", "swap,flip", *COMMON, "--out", str(tmp_path / f"m{n}")]) == 0
    a, b = _weights(tmp_path / "m0/left/model.pt"), _weights(tmp_path / "m2/left/model.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    capsys.readouterr()


@pytest.mark.parametrize("extra, message", [
    ([], "DataLoader workers read pair folders"),
    (["--pairs", "nowhere"], "nowhere"),
])
def test_workers_need_a_pair_folder(tmp_path, capsys, extra, message):
    assert main(["vo", "train", "--action", "forward", "--workers", "2", *extra, *COMMON,
                 "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m").exists()


def test_a_pair_folder_of_other_sensors_is_refused(tmp_path, capsys):
    assert main(["vo", "pairs", "--actions", "forward", "--sensor-noise", "gaussian:0.1", *COMMON,
                 "--out", str(tmp_path / "pairs")]) == 0
    assert main(["vo", "train", "--action", "forward", "--pairs", str(tmp_path / "pairs"), *COMMON,
                 "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip()
    assert "pairs with sensor_noise 'gaussian:0.1'; these settings train with None" in err and len(err.splitlines()) == 1
    assert main(["vo", "train", "--action", "forward", "--pairs", str(tmp_path / "pairs"), "--sensor-noise",
                 "gaussian:0.1", *COMMON, "--out", str(tmp_path / "m2")]) == 0
