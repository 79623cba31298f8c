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
from posenoise.allocator import keep_freed_memory
if sys.argv[1].startswith("keep"):
    assert keep_freed_memory() is (sys.argv[1] == "keep")
block = bytearray(8 << 20)  # 2,048 pages allocated, written (zeroed) and freed
del block
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
block = bytearray(8 << 20)  # fresh pages fault, kept ones do not
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
_GLIBC = (os.confstr("CS_GNU_LIBC_VERSION") or "").startswith("glibc")


def _always_huge_pages() -> bool:
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled", encoding="ascii") as f:
            return "[always]" in f.read()
    except OSError:
        return False


@pytest.mark.skipif(not _GLIBC, reason="glibc's malloc only")
def test_kept_memory_is_not_faulted_in_again():
    """keep_freed_memory: a freed 8 MiB block is reused without page faults; by default glibc maps it
    afresh and each of its 2,048 pages faults again (a bytearray: numpy would ask for huge pages, which
    fault 2 MiB at a time). One process each, as the setting is the process's; the runner's own malloc
    settings are removed from the children's environment."""
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "MALLOC_MMAP_THRESHOLD_",
                                                             "MALLOC_TRIM_THRESHOLD_")}

    def faults(mode: str, extra: dict | None = None) -> int:
        out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True,
                             env={**env, **(extra or {})})
        return int(out.stdout)

    kept = faults("keep")
    assert kept < 50
    if _always_huge_pages():
        pytest.skip("transparent huge pages always on: the default's faults are not countable per page")
    assert faults("default") > 1500
    assert faults("keep-but-user-set", {"GLIBC_TUNABLES": "glibc.malloc.perturb=0"}) > 1500


def test_kept_memory_refuses_impossible_thresholds_and_respects_the_users_tunables(monkeypatch):
    from posenoise.allocator import keep_freed_memory, user_tunables
    from posenoise.errors import PosenoiseError

    for bad in ((64 << 20, 1 << 20), (0, 1 << 20), (1 << 20, 2**31), (1 << 20, 0)):
        with pytest.raises(PosenoiseError, match="mmap threshold must lie in"):
            keep_freed_memory(*bad)
    assert user_tunables({"MALLOC_TRIM_THRESHOLD_": "131072"}) and user_tunables({"MALLOC_MMAP_THRESHOLD_": "1"})
    assert user_tunables({"GLIBC_TUNABLES": "glibc.rtld.nns=2:glibc.malloc.trim_threshold=1"})
    assert not user_tunables({"GLIBC_TUNABLES": "glibc.rtld.nns=2"}) and not user_tunables({})
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert keep_freed_memory() is False
