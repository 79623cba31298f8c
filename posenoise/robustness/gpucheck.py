"""``posenoise gpu-check`` (``scripts/gpu-check``, ``make gpu-check``): what a GPU machine gives, in a few minutes, as one JSON.

1. The host: GPUs (name, memory, compute capability), torch and its CUDA / cuDNN build, native
   bfloat16, the CPU threads.
2. ``vo bench`` on the device (the quick profile's 64x64 model and batch; the loop with its rendered
   pairs against the model alone).
3. ``memory bench`` on the device (the SMNet memory update: the features, scatters and GRU there,
   the projection on the CPU).
4. A slice of the paper profile's VO training on the device: the action-embedding stage at 320x240,
   batch 128, on ``slice_pairs`` pairs per action for one epoch (rendering included, as a real run's
   first epoch), timed; from its samples per second, the paper profile's VO training time (100,000
   pairs per action, 150 epochs, one model over the three actions) and the per-action stages'.
5. The slice's model, trained on the device, predicting the same frames on the device and on the
   CPU (its file loaded on each): the largest difference of the deltas (float tolerance expected).
6. With two or more GPUs, a two-process torchrun ``vo train`` at smoke size on ``nccl``.

``--device cpu --quick`` runs the same on the CPU at tiny sizes: what the test suite checks (no test
needs a GPU). On a machine without CUDA, ``--device cuda`` (the default) exits with status 2.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

from posenoise.config import load_config
from posenoise.devices import resolve_device
from posenoise.training import Runtime

__all__ = ["host_info", "gpu_check", "summary_lines"]


def host_info(device: torch.device) -> dict[str, Any]:
    """The machine and the torch build (posenoise.benchmarks.host_info), CUDA's build, and each GPU."""
    from posenoise.benchmarks import host_info as cpu_host

    base = cpu_host()
    info: dict[str, Any] = {**base, "cuda_build": torch.version.cuda, "cudnn": torch.backends.cudnn.version(),
                            "cpu_threads": base["torch_threads"], "device": str(device),
                            "precision": Runtime.create(device).precision.describe()}
    if torch.cuda.is_available():
        info["gpus"] = [{"name": torch.cuda.get_device_name(i),
                         "memory_gib": round(torch.cuda.get_device_properties(i).total_memory / 2**30, 1),
                         "capability": ".".join(map(str, torch.cuda.get_device_capability(i)))}
                        for i in range(torch.cuda.device_count())]
    return info


def _training_slice(device: torch.device, pairs: int, out: Path) -> dict[str, Any]:
    """One epoch of the paper profile's action-embedding stage on ``pairs`` pairs per action."""
    from posenoise.vo.train import UNIFIED, settings_from_config, train_stage

    cfg = load_config("paper")
    settings = settings_from_config(cfg, UNIFIED, train_pairs=pairs, val_pairs=max(8, pairs // 8), epochs=1,
                                    houses=2)
    t0 = time.perf_counter()
    result = train_stage(settings, out, force=True, progress=False, runtime=Runtime.create(device), tensorboard=False)
    seconds = time.perf_counter() - t0
    sps = 3 * pairs / seconds
    paper = cfg.vo
    p = paper.train_pairs_per_action
    epoch_samples = 3 * p
    per_action = 5 * p * paper.epochs + 4 * p * paper.joint_epochs
    return {"pairs_per_action": pairs, "image_hw": list(settings.image_hw), "batch_size": settings.batch_size,
            "seconds": round(seconds, 1), "samples_per_s": round(sps, 1), "val_mae": result.val_mae,
            "paper_estimate": {"unified_hours": round(epoch_samples * paper.epochs / sps / 3600, 1),
                               "per_action_stages_hours": round(per_action / sps / 3600, 1),
                               "note": "the measured slice's samples/s (rendering included) times the paper "
                                       "profile's samples: unified 3P per epoch; per-action forward P, left and "
                                       "right 2P each (their own pairs and the other turn's, swapped), the joint "
                                       "stage about 4P (two models on both turns' pairs); validation not included"}}


def _cross_device(models_dir: Path, device: torch.device, steps: int = 32) -> dict[str, Any]:
    """One model file's predictions on ``device`` against the CPU's, on the same random frames."""
    import numpy as np

    from posenoise.vo.predict import load_vo_set, predict_deltas

    rng = np.random.default_rng(0)
    on = [load_vo_set(models_dir, device=d) for d in (device, torch.device("cpu"))]
    h, w = on[0].input_hw
    rgb = rng.integers(0, 256, (steps + 1, h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 6.0, (steps + 1, h, w)).astype(np.float32)
    actions = rng.integers(1, 4, steps)
    a, b = (predict_deltas(vo, rgb, depth, actions) for vo in on)
    diff = np.abs(a - b)
    return {"devices": [str(vo.device) for vo in on], "steps": steps, "max_abs_diff": float(diff.max()),
            "max_rel_diff": float((diff / np.maximum(np.abs(b), 1e-6)).max())}


def _ddp_smoke(out: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "posenoise", "vo", "train",
           "--action", "forward", "--profile", "smoke", "--device", "cuda", "--out", str(out), "--quiet"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    return {"returncode": p.returncode, "seconds": round(time.perf_counter() - t0, 1),
            "stderr_tail": p.stderr[-800:] if p.returncode else ""}


def gpu_check(out: str | os.PathLike, *, device: str = "cuda", quick: bool = False) -> dict[str, Any]:
    """Run the checks of the module docstring on ``device`` and write ``out`` (JSON); ``quick``: tiny
    sizes (the tests' run on the CPU)."""
    from posenoise.emqa.memory_bench import bench_memory
    from posenoise.vo.bench import bench_vo

    dev = resolve_device(device)
    work = Path(out).with_suffix(".work")
    doc: dict[str, Any] = {"host": host_info(dev), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    t0 = time.perf_counter()
    vo_cfg = load_config("smoke" if quick else "quick")
    doc["vo_bench"] = bench_vo(vo_cfg, pairs=32 if quick else 512, epochs=2, runtime=Runtime.create(dev))
    doc["memory_bench"] = {**bench_memory(size=16 if quick else 128, cells=32 if quick else 250,
                                          feature_dim=8 if quick else 64, memory_dim=8 if quick else 256,
                                          frames=8 if quick else 64, repeats=1 if quick else 5, device=str(dev))}
    doc["paper_vo_slice"] = _training_slice(dev, 8 if quick else 256, work / "slice")
    doc["cross_device"] = _cross_device(work / "slice", dev)
    gpus = torch.cuda.device_count() if dev.type == "cuda" else 0
    doc["ddp_nccl"] = _ddp_smoke(work / "ddp") if gpus >= 2 else {"skipped": f"{gpus} GPU(s): needs two"}
    doc["seconds"] = round(time.perf_counter() - t0, 1)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(doc, indent=1, default=str) + "\n")
    return doc


def summary_lines(doc: dict[str, Any]) -> list[str]:
    """What a person reads of the check's JSON."""
    h, s = doc["host"], doc["paper_vo_slice"]
    name = h["gpus"][0]["name"] if h.get("gpus") else h["cpu"]
    return [f"{name}, torch {h['torch']} (CUDA {h['cuda_build']}), {h['precision']}",
            f"vo bench: loop {doc['vo_bench']['loop_sps']:.0f} / model {doc['vo_bench']['model_sps']:.0f} samples/s",
            f"paper VO slice: {s['samples_per_s']:.0f} samples/s -> the unified stage "
            f"{s['paper_estimate']['unified_hours']} h at the paper profile",
            f"memory bench: {doc['memory_bench']['memory_fps']:.0f} frames/s (GRU {doc['memory_bench']['gru_fps']:.0f})",
            f"one model on {' and '.join(doc['cross_device']['devices'])}: deltas differ by at most "
            f"{doc['cross_device']['max_abs_diff']:.2e}"]
