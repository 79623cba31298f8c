"""``posenoise bench``: every benchmark at once, with the host it ran on.

Each component's bench measures its rate beside the bare library call it wraps, in the same run
(docs/benchmarks.md). This module runs them ``runs`` times each and reports one table, the host
first (CPU model, instruction sets, threads, torch build), so figures from two hosts can be read
side by side:

    render        ``sim bench --size 128``: the batched render against bare per-frame ``cast_rays``
                  (goal >= 0.9), and frame by frame.
    vo loop       ``vo bench --profile quick``: the training loop against the model alone (>= 0.9).
    vo step       the same run: the step's GFLOP/s against the host's peak, the faster of a float32
                  matmul and a float32 convolution (>= 0.5).
    memory        ``memory bench``: projection + update against a bare ``scatter_reduce`` (>= 0.8).

``quick``: tiny sizes, for the tests (the figures then mean nothing).
"""

from __future__ import annotations

import platform
from typing import Any, Callable

import torch

from posenoise.threads import cores

__all__ = ["GOALS", "host_info", "run_benches", "bench_table"]

GOALS: dict[str, float] = {"render": 0.9, "vo loop": 0.9, "vo step": 0.5, "memory": 0.8}
"""Each row's goal: the least ratio against its bare reference (issue 21)."""

_ISA = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile")


def _cpu_model_and_flags() -> tuple[str, set[str]]:
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and value.strip():
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                if flags and model:
                    break
    except OSError:  # not Linux: the model from platform, no flags
        pass
    return model, flags


def host_info() -> dict[str, Any]:
    """The machine and the torch build: what a figure needs beside it to be compared."""
    model, flags = _cpu_model_and_flags()
    return {"cpu": model, "isa": [f for f in _ISA if f in flags], "cores": cores(),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "native_bfloat16": "avx512_bf16" in flags or "amx_bf16" in flags,
            "python": platform.python_version(), "system": platform.system()}


def _sizes(quick: bool) -> dict[str, dict[str, Any]]:
    if quick:
        return {"sim": {"size": 32, "frames": 16}, "vo": {"profile": "smoke", "pairs": 8, "epochs": 1},
                "memory": {"size": 16, "cells": 32, "feature_dim": 8, "memory_dim": 8, "frames": 8, "repeats": 1}}
    return {"sim": {"size": 128, "frames": 300}, "vo": {"profile": "quick", "pairs": 512, "epochs": None},
            "memory": {"size": 128, "cells": 250, "feature_dim": 64, "memory_dim": 256, "frames": 64, "repeats": 5}}


def _one_run(quick: bool) -> dict[str, dict[str, Any]]:
    """One run of every bench: each row's ratio and its rate."""
    from posenoise.config import load_config
    from posenoise.datasets.jobs import bench_render
    from posenoise.datasets.render import RENDER_BATCH_FRAMES
    from posenoise.emqa.memory_bench import bench_memory
    from posenoise.vo.bench import bench_vo

    s = _sizes(quick)
    sim = bench_render(size=s["sim"]["size"], frames=s["sim"]["frames"], batches=(RENDER_BATCH_FRAMES,))
    vo = bench_vo(load_config(s["vo"]["profile"]), pairs=s["vo"]["pairs"], epochs=s["vo"]["epochs"])
    mem = bench_memory(**s["memory"])
    return {"render": {"ratio": sim["batched_ratio"][RENDER_BATCH_FRAMES], "rate": sim["batched"][RENDER_BATCH_FRAMES],
                       "unit": "frames/s", "frame_by_frame_ratio": sim["ratio"], "bare": sim["raycast_fps"]},
            "vo loop": {"ratio": vo["ratio"], "rate": vo["loop_sps"], "unit": "samples/s", "bare": vo["model_sps"]},
            "vo step": {"ratio": vo["peak_fraction"], "rate": vo["step_gflops"], "unit": "GFLOP/s",
                        "bare": vo["peak_gflops"]},
            "memory": {"ratio": mem["ratio"], "rate": mem["memory_fps"], "unit": "frames/s", "bare": mem["scatter_fps"]}}


def run_benches(*, runs: int = 3, quick: bool = False,
                progress: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """Every bench ``runs`` times (module docstring): ``{"host", "runs", "rows": {name: {"ratios",
    "rates", "unit", "bare", "goal", "met"}}}``; ``met``: every run's ratio at or above the goal."""
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        from posenoise.errors import PosenoiseError

        raise PosenoiseError(f"must be an integer >= 1. Got {runs!r}", param="runs")
    done = []
    for k in range(runs):
        progress(f"[bench] run {k + 1} of {runs}")
        done.append(_one_run(quick))
    rows = {}
    for name in GOALS:
        per = [d[name] for d in done]
        rows[name] = {"ratios": [r["ratio"] for r in per], "rates": [r["rate"] for r in per], "unit": per[0]["unit"],
                      "bare": [r["bare"] for r in per], "goal": GOALS[name],
                      "met": all(r["ratio"] >= GOALS[name] for r in per)}
        if name == "render":
            rows[name]["frame_by_frame_ratios"] = [r["frame_by_frame_ratio"] for r in per]
    return {"host": host_info(), "runs": runs, "quick": quick, "rows": rows}


def _span(values: list[float], digits: int) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:.{digits}f}" if f"{lo:.{digits}f}" == f"{hi:.{digits}f}" else f"{lo:.{digits}f}-{hi:.{digits}f}"


def bench_table(doc: dict[str, Any]) -> list[str]:
    """The report as text: the host, then one line per row (ratio span over the runs, rate, goal)."""
    h = doc["host"]
    lines = [f"host: {h['cpu']}, {h['cores']} cores, torch {h['torch']} ({h['torch_cpu_capability']}, "
             f"{h['torch_threads']} threads), ISA {' '.join(h['isa']) or '-'}, "
             f"{'native' if h['native_bfloat16'] else 'no native'} bfloat16",
             f"{'bench':<9} {'ratio':>11} {'goal':>6} {'met':>4}  rate over {doc['runs']} run(s)"]
    for name, r in doc["rows"].items():
        lines.append(f"{name:<9} {_span(r['ratios'], 2):>11} {r['goal']:>6.2f} {'yes' if r['met'] else 'no':>4}  "
                     f"{_span(r['rates'], 0 if r['unit'] != 'GFLOP/s' else 1)} {r['unit']} "
                     f"(bare {_span(r['bare'], 0 if r['unit'] != 'GFLOP/s' else 1)})")
    return lines
