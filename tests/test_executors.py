"""The study on Ray (posenoise.robustness.executors) against the local executor, and runs that are
killed, resumed, or started twice on one directory.

The Open3D-refined rows of Table 2 are compared to 1e-9 relative, every other row exactly: Open3D's
RGB-D odometry sums over threads, so two runs of it on the same frames differ by about 1e-15 (the
same between two local runs; docs/vo.md). Everything trained (the VO sets, the encoder, the Fig. 8
models) gives the same bytes, so its rows are equal.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from posenoise.cli import main
from posenoise.parallel import map_tasks, parse_executor
from posenoise.robustness.stages import STAGE_FILE, StageRunner, read_stage

RUN = [sys.executable, "-m", "posenoise", "reproduce", "--profile", "smoke", "--quiet"]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "RAY_DEDUP_LOGS": "0"}


def _reproduce(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(RUN + ["--out", str(out), *extra], env=_env(), capture_output=True, text=True, timeout=1200)


def _rows(out: Path) -> list[dict]:
    return json.loads((out / "results.json").read_text())["rows"]


def _assert_close(x, y, where: str) -> None:
    """``x == y``, floats (in nested rows too) to 1e-9 relative."""
    if isinstance(x, dict):
        assert isinstance(y, dict) and x.keys() == y.keys(), where
        for k in x:
            _assert_close(x[k], y[k], f"{where}.{k}")
    elif isinstance(x, list):
        assert isinstance(y, list) and len(x) == len(y), where
        for i, (u, v) in enumerate(zip(x, y)):
            _assert_close(u, v, f"{where}[{i}]")
    elif isinstance(x, float):
        assert math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12), (where, x, y)
    else:
        assert x == y, where


def _assert_same_rows(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        if "Open3D" in str(x.get("method", "")):
            _assert_close(x, y, str(x["method"]))
        else:
            assert x == y


def _stages_consistent(root: Path) -> list[str]:
    """Every finished stage under ``root`` whose manifest matches its files (the check a run makes)."""
    names = []
    for doc_path in root.rglob(STAGE_FILE):
        if any(p.startswith(".") for p in doc_path.relative_to(root).parts):
            continue
        doc = read_stage(doc_path.parent)
        assert doc is not None, doc_path
        name = doc_path.parent.relative_to(root).as_posix()
        assert StageRunner(root, log=lambda line: None).check(name, doc["key_hash"]) is None, name
        names.append(name)
    return sorted(names)


def test_executor_names():
    assert parse_executor("local") == ("local", None)
    assert parse_executor("ray") == ("ray", None)
    assert parse_executor("ray:auto") == ("ray", "auto")
    assert parse_executor("ray:ray://head:10001") == ("ray", "ray://head:10001")


@pytest.mark.parametrize("bad", ["mpi", "ray:", "local:x", ""])
def test_an_unknown_executor_exits_2_naming_it_before_any_work(tmp_path, capsys, bad):
    out = tmp_path / "study"
    assert main(["reproduce", "--profile", "smoke", "--executor", bad, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "executor must be local" in err[0]
    assert not out.exists()


def test_vo_study_refuses_an_unknown_executor_before_any_work(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["vo", "study", "--profile", "smoke", "--executor", "mpi", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("posenoise: error: --executor executor must be local")
    assert not out.exists()


@pytest.mark.slow
def test_vo_study_on_ray_gives_the_local_summary(tmp_path):
    """vo study's stages as Ray tasks (the rows' and seeds' trainings side by side): the local summary
    (the refined rows to Open3D's thread-sum rounding), every stage's manifest consistent."""
    from posenoise.config import load_config
    from posenoise.robustness.vo_study import run_vo_study

    cfg = load_config("smoke", overrides=["vo.train_pairs_per_action=8", "vo.val_pairs_per_action=4"])
    args = dict(seeds=1, parts=("table2",), eval_houses=1, max_steps=40, crop_steps=30, log=lambda line: None)
    local = run_vo_study(tmp_path / "local", cfg, **args)
    ray = run_vo_study(tmp_path / "ray", cfg, executor="ray", **args)
    assert local.keys() == ray.keys() and local["evals"].keys() == ray["evals"].keys()
    for name, rows in local["evals"].items():
        _assert_same_rows([{k: v for k, v in r.items() if k != "per_seed"} for r in rows],
                          [{k: v for k, v in r.items() if k != "per_seed"} for r in ray["evals"][name]])
    assert _stages_consistent(tmp_path / "ray") == _stages_consistent(tmp_path / "local")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "study"
    p = _reproduce(out)
    assert p.returncode == 0, p.stderr[-3000:]
    return out


@pytest.mark.slow
def test_ray_writes_the_local_executors_rows(uninterrupted, tmp_path):
    p = _reproduce(tmp_path / "study", "--executor", "ray")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "[ray] stages as Ray tasks" in p.stdout
    _assert_same_rows(_rows(uninterrupted), _rows(tmp_path / "study"))
    assert _stages_consistent(tmp_path / "study") == _stages_consistent(uninterrupted)


def _kill_at(out: Path, delay_s: float, *extra: str) -> int:
    """Start the study, SIGKILL its whole process group (Ray's processes too) after ``delay_s``; the exit status."""
    p = subprocess.Popen(RUN + ["--out", str(out), *extra], env=_env(), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        return p.wait(timeout=delay_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        return p.wait()


@pytest.mark.slow
@pytest.mark.parametrize("executor", ["local", "ray"])
def test_killed_at_five_random_moments_ends_with_the_uninterrupted_rows(uninterrupted, tmp_path, executor):
    """SIGKILL at five random moments (seeded), resumed after each: the rows of an uninterrupted run,
    and every finished stage kept (a stage finished before a kill is skipped by the next run)."""
    out, extra = tmp_path / "study", ("--executor", executor)
    delays = np.sort(np.random.default_rng(20261224).uniform(4.0, 40.0, 5))
    finished_before: set[str] = set()
    for delay in delays:
        _kill_at(out, float(delay), *extra)
        now = set(_stages_consistent(out)) if out.exists() else set()
        assert finished_before <= now  # nothing finished was lost or redone into inconsistency
        finished_before = now
    p = _reproduce(out, *extra)
    assert p.returncode == 0, p.stderr[-3000:]
    for name in finished_before:
        assert f"[skip] {name}: complete" in p.stdout, name
    _assert_same_rows(_rows(uninterrupted), _rows(out))


@pytest.mark.slow
def test_two_runs_started_at_once_leave_one_consistent_set_of_stages(uninterrupted, tmp_path):
    """Two local runs on one directory: where one reaches a stage the other is running it stops with
    status 2 naming the holder; what either finished is consistent, and a third run completes it with
    the uninterrupted rows."""
    out = tmp_path / "study"
    procs = [subprocess.Popen(RUN + ["--out", str(out)], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    results = [(p.wait(timeout=1200), p.stderr.read()) for p in procs]
    codes = [rc for rc, _ in results]
    assert sorted(codes) == [0, 2], results  # the later one met a stage the other was running
    for rc, err in results:
        if rc == 2:
            assert "is being run by" in err.strip().splitlines()[-1]
    _stages_consistent(out)
    p = _reproduce(out)
    assert p.returncode == 0, p.stderr[-3000:]
    _assert_same_rows(_rows(uninterrupted), _rows(out))


def test_noise_sweep_on_ray_gives_the_local_rows(tmp_path):
    """The grid's points as Ray tasks (a local Ray of this machine's CPUs): the same rows, in order."""
    args = dict(multipliers=(0.5, 1.0), controllers=("ILQR", "Proportional"), modes=("independent",), generated=2,
                seed=3, progress=False)
    from posenoise.noise.tables import noise_sweep

    local = noise_sweep(tmp_path / "local", **args)
    ray = noise_sweep(tmp_path / "ray", executor="ray", **args)
    assert ray == local and len(local) == 4
    assert json.loads((tmp_path / "ray/results.json").read_text())["rows"] == ray


def test_map_tasks_runs_here_in_order():
    assert map_tasks(pow, [(2, 3), (3, 2)]) == [8, 9]
