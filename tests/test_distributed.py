"""Data-parallel VO training under torchrun (gloo, CPU) against one process, and its exact resume.

Two processes share each global batch of ``vo.batch_size`` (posenoise.distributed), so they must
train the model one process trains: the same per-epoch losses to rounding (within 1e-4 relative),
the same weights to float tolerance, and the input normaliser's statistics the same to 1e-12. What
cannot be bit for bit: the order of float additions (a share's mean, then the all-reduce), which
Adam amplifies in parameters whose gradients are near zero (it steps by about ``lr`` whatever the
gradient's size). Measured at smoke size (2026-12-24, 2-core AMD EPYC): per-action stages' losses
agree to about 1e-7 relative and their parameters to 4e-8 - 2e-6 relative (L2); a joint stage run
from the same left / right models 9e-6 in loss, but from left / right models trained apart by 1 and
2 processes (a whole ``--action all`` chain), the rounding of the earlier stages compounds to 5e-4
in its loss, so the joint stage is compared from the same starting models.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from posenoise.distributed import DataParallel, sharded_rows
from posenoise.seeding import Dropout, torch_generator, use_generator

# the half-width model the 1e-4 agreement was measured on: at the smoke profile's width 8 the two
# runs' losses after two epochs differ by 1.2e-3 relative (3.3358e-05 vs 3.3398e-05, left stage), the
# summation order of the reduced gradients weighing more in a net of 8-channel layers
SMOKE = ["--profile", "smoke", "--set", "vo.epochs=2", "--set", "vo.base_width=32", "--quiet"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _posenoise(*args: str, nproc: int = 1) -> list[str]:
    if nproc == 1:
        return [sys.executable, "-m", "posenoise", *args]
    return [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc), "--master_addr",
            "127.0.0.1", "--master_port", str(_free_port()), "-m", "posenoise", *args]


def _train(out: Path, action: str, nproc: int, *extra: str) -> None:
    if nproc == 1:  # the one-process reference in this process, on one thread as the subprocesses run
        from posenoise.cli import main

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            assert main(["vo", "train", "--action", action, "--out", str(out), *SMOKE, *extra]) == 0
        finally:
            torch.set_num_threads(threads)
        return
    p = subprocess.run(_posenoise("vo", "train", "--action", action, "--out", str(out), *SMOKE, *extra, nproc=nproc),
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]


def _logs_of_one_and_two(tmp_path: Path, *command: str) -> dict[int, list[dict[str, str]]]:
    """``log.csv`` rows of ``posenoise COMMAND --out DIR`` run by one process and by two under torchrun."""
    rows = {}
    for n in (1, 2):
        out = tmp_path / f"p{n}"
        p = subprocess.run(_posenoise(*command, "--out", str(out), nproc=n), env=_env(), capture_output=True,
                           text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        with open(out / "log.csv", newline="") as f:
            rows[n] = list(csv.DictReader(f))
    return rows


def _losses(run: Path) -> list[tuple[str, float]]:
    with open(run / "log.csv", newline="") as f:
        return [(r["epoch"] + r["model"], float(r["train_loss"])) for r in csv.DictReader(f)
                if not r["model"].endswith("+calibrated")]


def _state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def _assert_same_training(one: Path, two: Path, model: str = "model.pt") -> None:
    l1, l2 = _losses(one), _losses(two)
    assert [k for k, _ in l1] == [k for k, _ in l2] and l1
    for (k, a), (_, b) in zip(l1, l2):
        assert math.isclose(a, b, rel_tol=1e-4), (k, a, b)
    a, b = _state(one / model), _state(two / model)
    params = [k for k in a if a[k].dtype == torch.float32]
    va, vb = (torch.cat([s[k].double().flatten() for k in params]) for s in (a, b))
    assert float((va - vb).norm() / va.norm()) < 1e-4
    for k in (k for k in a if k.startswith("normalizer.")):  # float64 statistics, merged over the processes
        torch.testing.assert_close(a[k], b[k], rtol=1e-12, atol=0)


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """``one_process(action)``: the one-process run of a stage, trained once per module."""
    out = tmp_path_factory.mktemp("one")

    def stage(action: str) -> Path:
        if not (out / action / "results.json").is_file():
            _train(out, action, 1)
        return out / action

    return stage


@pytest.mark.parametrize("action", ["left", pytest.param("unified", marks=pytest.mark.slow)])
def test_two_processes_train_what_one_trains(one_process, tmp_path, action):
    """A turn stage (its batches mix own and swapped pairs) and the action-embedding model (three
    actions per batch, per-action statistics reduced over the processes)."""
    _train(tmp_path, action, 2)
    _assert_same_training(one_process(action), tmp_path / action)


@pytest.mark.slow
def test_joint_stage_over_two_processes(one_process, tmp_path):
    """The joint fine-tune (two models, the consistency losses) from the same left / right models."""
    for d, n in ((tmp_path / "one", 1), (tmp_path / "two", 2)):
        d.mkdir()
        for a in ("left", "right"):
            shutil.copytree(one_process(a), d / a)
        _train(d, "joint", n)
    for m in ("left.pt", "right.pt"):
        _assert_same_training(tmp_path / "one" / "joint", tmp_path / "two" / "joint", m)


@pytest.mark.slow
def test_killed_torchrun_resumes_to_the_same_weights(tmp_path):
    """SIGKILL to the launcher and both workers after the first epoch's state; resumed, the weights
    are those of an uninterrupted two-process run, bit for bit."""
    extra = ("--set", "vo.epochs=3", "--set", "vo.train_pairs_per_action=128")
    _train(tmp_path / "whole", "forward", 2, *extra)
    out = tmp_path / "cut"
    p = subprocess.Popen(_posenoise("vo", "train", "--action", "forward", "--out", str(out), *SMOKE, *extra, nproc=2),
                         env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    state = out / "forward" / "train_state.pt"
    deadline = time.monotonic() + 240
    while not state.is_file() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)  # every process of the group: the launcher and both workers
    p.wait()
    assert state.is_file() and not (out / "forward" / "results.json").exists(), "the run was not cut mid-way"
    _train(out, "forward", 2, *extra, "--resume")
    a, b = _state(tmp_path / "whole" / "forward" / "model.pt"), _state(out / "forward" / "model.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_dropout_rows_are_the_global_mask_sliced():
    """What each process draws is its rows of the mask one process draws for the whole batch."""
    x = torch.ones(10, 7)
    whole = Dropout(0.5)
    use_generator(whole, torch_generator(3))
    full = whole.train()(x)
    parts = []
    for rank in range(3):
        d = Dropout(0.5)
        use_generator(d, torch_generator(3))
        s = DataParallel(rank=rank, world=3).shard(10)
        d.rows = (s.start, s.stop, 10)
        parts.append(d.train()(x[s]))
    assert torch.equal(torch.cat(parts), full)


def test_shards_cover_the_batch_once():
    for n in (0, 1, 5, 16, 17):
        for world in (1, 2, 3, 8):
            rows = [i for r in range(world) for i in range(n)[DataParallel(rank=r, world=world).shard(n)]]
            assert rows == list(range(n))


def test_sharded_rows_sets_and_clears_each_dropouts_share():
    a, b = Dropout(0.5), torch.nn.Sequential(torch.nn.Linear(2, 2), Dropout(0.2))
    with sharded_rows([a, b], DataParallel(rank=1, world=2), 9):
        assert a.rows == b[1].rows == (4, 9, 9)
    assert a.rows is None and b[1].rows is None
    with sharded_rows([a], DataParallel(), 9):  # one process: nothing to slice
        assert a.rows is None


_SHARE = """
import json, sys
import torch
from posenoise.training import Runtime
out, results = sys.argv[1], {}
rt = Runtime.create("cpu", distributed=True)
for n in (5, 1):  # shares of 3 + 2 rows, and of 1 + none
    g = torch.Generator().manual_seed(0)
    model = torch.nn.ModuleDict({"used": torch.nn.Linear(3, 2), "unused": torch.nn.Linear(2, 1)})
    for p in model.parameters():
        torch.nn.init.normal_(p, generator=g)
    x, y = torch.randn(n, 3, generator=g), torch.randn(n, 2, generator=g)
    x, y = rt.local(n, x, y)
    pred = model["used"](x)
    loss, part = rt.share_loss(((pred - y) ** 2).mean(), x.shape[0], n, pred)
    opt = torch.optim.SGD(model.parameters(), lr=1.0, weight_decay=0.5)  # decay moves a parameter given a gradient
    rt.step(opt, loss)
    (total,) = rt.total([part])
    results[n] = {"total": total, "state": {k: v.tolist() for k, v in model.state_dict().items()}}
if rt.is_main:
    json.dump(results, open(out, "w"))
"""


def test_shared_steps_equal_one_process_step_with_odd_and_empty_shards(tmp_path):
    """Two processes' steps on shares of a batch of 5 (3 + 2) and of 1 (1 + none) give the weights of
    one process's step on the global mean loss, with SGD (no normalisation to hide a wrong gradient
    scale); a parameter no process has a gradient for is skipped by the optimiser, as it is alone
    (SGD's weight decay would move it if it were given a zero gradient: its weights would differ)."""
    results = {}
    for world in (1, 2):
        port, out = _free_port(), tmp_path / f"w{world}.json"
        procs = [subprocess.Popen([sys.executable, "-c", _SHARE, str(out)], env={
            **_env(), "WORLD_SIZE": str(world), "RANK": str(r), "LOCAL_RANK": str(r), "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port)}) for r in range(world)]
        assert [p.wait(timeout=120) for p in procs] == [0] * world
        results[world] = json.loads(out.read_text())
    assert set(results[1]) == set(results[2]) == {"5", "1"}
    for n in ("5", "1"):
        one, two = results[1][n], results[2][n]
        assert math.isclose(one["total"], two["total"], rel_tol=1e-6)
        for k, v in one["state"].items():
            torch.testing.assert_close(torch.tensor(two["state"][k]), torch.tensor(v), rtol=1e-6, atol=1e-7)


def test_a_command_that_is_not_data_parallel_is_refused_under_torchrun(tmp_path, monkeypatch, capsys):
    """torchrun starting N copies of a one-process command would write its files N times."""
    from posenoise.cli import main

    monkeypatch.setenv("WORLD_SIZE", "2")
    out = tmp_path / "m"
    assert main(["semmap", "eval", "--model", str(tmp_path), "--episodes", str(tmp_path), "--profile", "smoke",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'semmap eval' runs in one process, not over torchrun's 2" in err[0]
    assert "vo train" in err[0] and "semmap train" in err[0] and not out.exists()


@pytest.mark.slow
def test_encoder_over_two_processes(tmp_path):
    """ego train under torchrun: one process's per-epoch losses (to 1e-4) and validation scores (an
    argmax per pixel: near-tied logits flip with the rounding, measured 10 of 8,192 validation pixels
    after two epochs, so the scores agree to 0.25 % of the pixels)."""
    rows = _logs_of_one_and_two(tmp_path, "ego", "train", "--profile", "smoke", "--set", "ego.epochs=2", "--quiet")
    assert len(rows[1]) == len(rows[2]) == 2
    for a, b in zip(rows[1], rows[2]):
        assert math.isclose(float(a["train_loss"]), float(b["train_loss"]), rel_tol=1e-4)
        assert abs(float(a["val_acc"]) - float(b["val_acc"])) <= 2.5e-3
        assert abs(float(a["val_miou"]) - float(b["val_miou"])) <= 2.5e-3


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """Smoke-sized short-tour episodes (memory build) and a mapper trained on them by one process."""
    from posenoise.cli import main

    d = tmp_path_factory.mktemp("episodes")
    assert main(["scenes", "make", "--count", "3", "--seed", "5", "--out", str(d / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(d / "scenes"), "--short-count", "3", "--out", str(d / "tours")]) == 0
    assert main(["memory", "build", "--tours", str(d / "tours"), "--profile", "smoke", "--set",
                 "qa.min_instance_pixels=3", "--quiet", "--short", "--out", str(d / "short")]) == 0
    return d


def _assert_same_weights(one: Path, two: Path) -> None:
    a, b = (torch.load(p, map_location="cpu", weights_only=True)["state_dict"] for p in (one, two))
    va, vb = (torch.cat([s[k].double().flatten() for k in a if s[k].is_floating_point()]) for s in (a, b))
    assert float((va - vb).norm() / va.norm()) < 1e-4


@pytest.mark.slow  # the shared BatchNorm averages are checked in the default suite on threads (below)
def test_semmap_training_over_two_processes(episodes, tmp_path):
    """semmap train, two episodes a step: two processes (one each) train what one process trains, the
    same per-epoch losses to 1e-4 and the same weights; only rank 0 writes."""
    rows = _logs_of_one_and_two(tmp_path, "semmap", "train", "--episodes", str(episodes / "short"), "--epochs", "2",
                                "--batch-episodes", "2", "--profile", "smoke", "--quiet")
    assert len(rows[1]) == len(rows[2]) == 2
    for a, b in zip(rows[1], rows[2]):
        assert math.isclose(float(a["train_loss"]), float(b["train_loss"]), rel_tol=1e-4), (a, b)
        assert abs(float(a["val_miou"]) - float(b["val_miou"])) <= 1e-3
    _assert_same_weights(tmp_path / "p1/model.pt", tmp_path / "p2/model.pt")
    for n in (1, 2):
        doc = json.loads((tmp_path / f"p{n}/results.json").read_text())
        assert doc["processes"] == n and doc["precision"] == "float32"
        assert "batch_episodes: 2" in (tmp_path / f"p{n}/config.yaml").read_text()
    assert len(list((tmp_path / "p2/tensorboard").iterdir())) == 1  # one writer: rank 0's


@pytest.mark.slow
def test_question_answering_over_two_processes(episodes, tmp_path):
    """qa train (LingUNet, four questions a step): two processes' losses and weights are one's."""
    mapper = episodes / "mapper"
    if not (mapper / "model.pt").is_file():
        p = subprocess.run(_posenoise("semmap", "train", "--episodes", str(episodes / "short"), "--epochs", "1",
                                      "--profile", "smoke", "--quiet", "--out", str(mapper)),
                           env=_env(), capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
    rows = _logs_of_one_and_two(tmp_path, "qa", "train", "--model", "lingunet", "--episodes", str(episodes / "short"),
                                "--mapper", str(mapper), "--epochs", "2", "--profile", "smoke", "--set",
                                "qa.min_instance_pixels=3", "--quiet")
    assert len(rows[1]) == len(rows[2]) == 2
    for a, b in zip(rows[1], rows[2]):
        assert math.isclose(float(a["train_loss"]), float(b["train_loss"]), rel_tol=1e-4), (a, b)
    _assert_same_weights(tmp_path / "p1/model.pt", tmp_path / "p2/model.pt")


class _ThreadMember:
    """One member of an all-reduce among threads (a stand-in for a process group, for SequentialNorms)."""

    active = True

    def __init__(self, parts: list, barrier, rank: int) -> None:
        self.parts, self.barrier, self.rank = parts, barrier, rank

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        self.parts[self.rank] = values.clone()
        self.barrier.wait()
        out = sum(self.parts[1:], self.parts[0].clone())
        self.barrier.wait()
        return out


def test_sequential_norms_give_the_running_statistics_of_one_process():
    """Five samples forwarded one at a time through two BatchNorms: split 3 + 2 over two members, each
    member's running means, variances and counters are those of one process forwarding all five."""
    import copy
    import threading

    from torch import nn

    from posenoise.distributed import SequentialNorms

    g = torch_generator(7)
    net = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 2, 1),
                        nn.BatchNorm2d(2, momentum=0.3))
    xs = [torch.randn(1, 3, 8, 8, generator=g) * (i + 1) for i in range(5)]
    one = copy.deepcopy(net).train()
    with torch.no_grad():
        for x in xs:
            one(x)
    parts, barrier = [None, None], threading.Barrier(2)
    members = [copy.deepcopy(net).train() for _ in range(2)]

    def work(rank: int, share: range) -> None:
        norms = SequentialNorms(members[rank], _ThreadMember(parts, barrier, rank))
        norms.start()
        with torch.no_grad():
            for i in share:
                with norms.sample(i, len(xs)):
                    members[rank](xs[i])
        norms.finish(len(xs))

    threads = [threading.Thread(target=work, args=a) for a in ((0, range(0, 3)), (1, range(3, 5)))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ref = one.state_dict()
    for m in members:
        for k, v in m.state_dict().items():
            if "running" in k:
                torch.testing.assert_close(v, ref[k], rtol=1e-6, atol=1e-7)
            elif "num_batches" in k:
                assert int(v) == int(ref[k]) == 5
    assert not torch.equal(members[0].state_dict()["1.running_mean"], net.state_dict()["1.running_mean"])
