"""Run directories: config.yaml with versions and commit, results.json, no silent overwrite."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from posenoise.config import load_config
from posenoise.runs import RunError, open_run


def test_run_dir_files(tmp_path):
    cfg = load_config("smoke")
    run = open_run(tmp_path / "run", experiment="unit", config=cfg, command=["posenoise", "x"], alpha=0.5)
    doc = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    assert doc["experiment"] == "unit" and doc["command"] == ["posenoise", "x"]
    assert doc["params"] == {"alpha": 0.5}
    assert doc["config"]["vo"]["epochs"] == cfg.vo.epochs
    env = doc["environment"]
    assert env["packages"]["numpy"] == np.__version__ and env["python"].startswith("3.")
    assert env["git_commit"]  # a sha, sha-dirty, or "unknown" outside a checkout
    assert not (tmp_path / "run" / "results.json").exists()  # only written when the run completes
    run.write_results([{"multiplier": np.float64(0.5), "rmse": float("nan"), "n": np.int64(3)}], paper={"x": 0.068})
    res = json.loads((tmp_path / "run" / "results.json").read_text())
    assert res == {"experiment": "unit", "rows": [{"multiplier": 0.5, "rmse": None, "n": 3}], "paper": {"x": 0.068}}
    run.write_csv("t.csv", ["a", "b"], [[1, 0.25], ["x,y", 2]])
    assert (tmp_path / "run" / "t.csv").read_text() == 'a,b\n1,0.25\n"x,y",2\n'


def test_run_dir_refuses_to_overwrite(tmp_path):
    run = open_run(tmp_path, experiment="first")
    run.write_results([{"v": 1}])
    with pytest.raises(RunError, match="pass `force` to overwrite") as info:
        open_run(tmp_path, experiment="second")
    assert info.value.param == "out"
    assert json.loads((tmp_path / "results.json").read_text())["experiment"] == "first"
    open_run(tmp_path, experiment="second", force=True)
    assert not (tmp_path / "results.json").exists()  # stale results removed before the new run


def test_run_dir_bad_paths(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(RunError, match="not a directory"):
        open_run(f, experiment="e")
    run = open_run(tmp_path / "ok", experiment="e")
    for name in ("../escape.txt", "/abs.txt"):
        with pytest.raises(RunError, match="inside"):
            run.artifact(name)


def test_atomic_writes_get_the_umask_mode_not_mkstemps_0600(tmp_path):
    import os
    import stat

    from posenoise._io import atomic_write_text

    old = os.umask(0o027)
    try:
        p = atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o640
    assert os.umask(old) == old  # the process umask is left as it was
