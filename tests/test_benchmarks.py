"""posenoise bench: every bench over runs, with the host, as one table or one JSON object."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from posenoise.benchmarks import GOALS, bench_table, host_info, run_benches
from posenoise.cli import main


def test_host_names_the_cpu_its_instruction_sets_and_the_torch_build():
    h = host_info()
    assert h["cpu"] and h["cores"] >= 1 and h["torch_threads"] >= 1 and h["torch"]
    assert isinstance(h["isa"], list) and isinstance(h["native_bfloat16"], bool)
    assert h["torch_cpu_capability"]


def test_bench_reports_every_row_over_the_runs_against_its_goal(capsys):
    doc = run_benches(runs=2, quick=True)
    assert list(doc["rows"]) == list(GOALS) and doc["runs"] == 2
    for name, r in doc["rows"].items():
        assert len(r["ratios"]) == len(r["rates"]) == len(r["bare"]) == 2 and r["goal"] == GOALS[name]
        assert all(v > 0 for v in r["rates"] + r["bare"])
        assert r["met"] == all(v >= r["goal"] for v in r["ratios"])
    lines = bench_table(doc)
    assert lines[0].startswith("host: ") and len(lines) == 2 + len(GOALS)
    assert main(["bench", "--quick", "--runs", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out) == {"host", "runs", "quick", "rows"} and out["host"]["cpu"] == doc["host"]["cpu"]


@pytest.mark.parametrize("runs", ["0", "-1"])
def test_bench_refuses_a_bad_number_of_runs(capsys, runs):
    assert main(["bench", "--runs", runs]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--runs must be an integer >= 1" in err[0]


_FAULTS = """
import resource, sys
import numpy as np
from posenoise.allocator import keep_freed_memory
if sys.argv[1].startswith("keep"):
    assert keep_freed_memory() is (sys.argv[1] == "keep")
np.ones(8 << 20, np.uint8)  # allocated, written, freed
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
np.ones(8 << 20, np.uint8)  # 2048 pages: fresh ones fault, kept ones do not
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc"), reason="glibc's malloc only")
def test_kept_memory_is_not_faulted_in_again():
    """keep_freed_memory: a freed 8 MiB block is reused without page faults; by default glibc hands its
    pages back and the next block faults them in again (fewer than its 2,048 pages where transparent
    huge pages serve part of it: 507 on the 2-core host). One process each: the setting is the process's."""
    def faults(mode: str, env: dict | None = None) -> int:
        out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True,
                             env={**os.environ, **(env or {})})
        return int(out.stdout)

    kept = faults("keep")
    assert kept < 50
    assert faults("default") > kept + 200
    assert faults("keep-but-user-set", {"GLIBC_TUNABLES": "glibc.malloc.perturb=0"}) > kept + 200


def test_kept_memory_refuses_impossible_thresholds_and_respects_the_users_tunables(monkeypatch):
    from posenoise.allocator import keep_freed_memory
    from posenoise.errors import PosenoiseError

    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    if (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc"):
        with pytest.raises(PosenoiseError, match="mmap threshold must lie in"):
            keep_freed_memory(64 << 20)
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert keep_freed_memory() is False
