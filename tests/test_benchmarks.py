"""posenoise bench: every bench over runs, with the host, as one table or one JSON object."""

from __future__ import annotations

import json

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
