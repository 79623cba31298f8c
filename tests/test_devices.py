"""Device choice (posenoise.devices), the --device option and TensorBoard events of the VO trainer."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch

from posenoise.cli import main
from posenoise.config import ConfigError, load_config
from posenoise.devices import DeviceError, Precision, cpu_state, resolve_device

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without CUDA")


@no_cuda
def test_auto_is_the_cpu_without_cuda():
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device(None) == torch.device("cpu")
    assert resolve_device("CPU") == torch.device("cpu")


@no_cuda
@pytest.mark.parametrize("name", ["cuda", "cuda:0", "cuda:1"])
def test_cuda_without_cuda_is_refused(name):
    with pytest.raises(DeviceError, match="CUDA is not available on this machine"):
        resolve_device(name)


@pytest.mark.parametrize("name", ["gpu", "cuda:", "cuda:x", "cuda0", "mps", ""])
def test_names_that_are_no_device(name):
    with pytest.raises(DeviceError, match="device must be auto"):
        resolve_device(name)


def test_gpu_index_past_the_last(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(DeviceError, match=r"has 2 CUDA device\(s\) \(cuda:0 to cuda:1\)"):
        resolve_device("cuda:2")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)


def test_cpu_precision_is_float32_and_the_scaler_is_off():
    p = Precision(torch.device("cpu"))
    assert p.dtype is None and p.describe() == "float32"
    assert not p.scaler().is_enabled()


def test_cpu_state_detaches_and_keeps_the_containers():
    model = torch.nn.Linear(2, 1)
    state = {"model": model.state_dict(), "pair": (torch.ones(2, requires_grad=True), 3), "c": {"d": "x"}}
    out = cpu_state(state)
    assert type(out["model"]) is type(state["model"]) and out["model"]._metadata == state["model"]._metadata
    assert isinstance(out["pair"], tuple) and out["pair"][1] == 3 and out["c"] == {"d": "x"}
    assert not out["pair"][0].requires_grad and out["pair"][0].device.type == "cpu"
    torch.nn.Linear(2, 1).load_state_dict(out["model"])


def test_config_refuses_a_device_that_is_none():
    with pytest.raises(ConfigError, match="runtime.device must be"):
        load_config("smoke", overrides=["runtime.device=gpu"])
    assert load_config("smoke").runtime.device == "cpu"  # the tests' profile pins the CPU
    assert load_config("quick").runtime.device == "auto"


@no_cuda
def test_vo_train_on_cuda_without_cuda_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "models"
    rc = main(["vo", "train", "--action", "forward", "--profile", "smoke", "--device", "cuda", "--out", str(out),
               "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "CUDA is not available on this machine" in err[0]
    assert not out.exists()


@no_cuda
def test_vo_train_auto_runs_on_the_cpu_and_logs_tensorboard(tmp_path):
    """--device auto trains on the CPU here; the TensorBoard events hold log.csv's numbers."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "models"
    assert main(["vo", "train", "--action", "forward", "--profile", "smoke", "--set", "vo.epochs=3",
                 "--device", "auto", "--out", str(out), "--quiet"]) == 0
    results = json.loads((out / "forward" / "results.json").read_text())
    assert results["device"] == "cpu" and results["processes"] == 1 and results["precision"] == "float32"
    with open(out / "forward" / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    acc = EventAccumulator(str(out / "forward" / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"forward/train_loss", "forward/val_mae_x", "train/lr", "train/samples_per_s",
            "forward+calibrated/val_mae_yaw"} <= tags
    for key in ("train_loss", "train_mae_z", "val_mae_yaw"):
        events = [(e.step, e.value) for e in acc.Scalars(f"forward/{key}")]
        logged = [(int(r["epoch"]), float(r[key])) for r in rows if r["model"] == "forward"]
        assert [s for s, _ in events] == [s for s, _ in logged] == [1, 2, 3]
        for (_, v), (_, w) in zip(events, logged):
            assert math.isclose(v, w, rel_tol=1e-6)  # float32 in the event file
    assert all(e.value > 0 for e in acc.Scalars("train/samples_per_s"))


def test_vo_train_without_tensorboard_writes_no_events(tmp_path):
    out = tmp_path / "models"
    assert main(["vo", "train", "--action", "forward", "--profile", "smoke", "--no-tensorboard", "--out", str(out),
                 "--quiet"]) == 0
    assert (out / "forward" / "log.csv").is_file() and not (out / "forward" / "tensorboard").exists()


def _events_match_log(run, tags: dict[str, str], prefix: str = "") -> None:
    """Every ``tags`` column of ``run/log.csv`` is the TensorBoard scalar ``prefix + tag``, epoch by epoch."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    with open(run / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    acc = EventAccumulator(str(run / "tensorboard"))
    acc.Reload()
    for column, tag in tags.items():
        events = acc.Scalars(prefix + tag)
        assert [e.step for e in events] == [int(r["epoch"]) for r in rows]
        for e, r in zip(events, rows):
            assert math.isclose(e.value, float(r[column]), rel_tol=1e-6, abs_tol=1e-12)


def test_fit_writes_its_rows_as_events(tmp_path):
    """posenoise.training.fit (semmap, QA and EgoBuffer training): each epoch's row, as log.csv has it."""
    from posenoise.training import EventLog, Stopping, fit

    model = torch.nn.Linear(2, 1)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    x, y = torch.ones(4, 2), torch.zeros(4, 1)

    def train_epoch(epoch):
        loss = ((model(x) - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return {"train_loss": float(loss.detach())}

    fit(model, opt, stopping=Stopping(patience=5, max_epochs=4), train_epoch=train_epoch,
        validate=lambda: {"val_score": -float(((model(x) - y) ** 2).mean().detach())}, score="val_score", directory=tmp_path,
        curve=tmp_path / "log.csv", events=EventLog(tmp_path))
    _events_match_log(tmp_path, {"train_loss": "train_loss", "val_score": "val_score", "lr": "lr"})


def test_ego_train_writes_events_beside_its_log(tmp_path):
    out = tmp_path / "ego"
    assert main(["ego", "train", "--profile", "smoke", "--set", "ego.epochs=2", "--out", str(out), "--quiet"]) == 0
    _events_match_log(out, {"train_loss": "train_loss", "val_miou": "val_miou", "val_acc": "val_acc"})
    assert json.loads((out / "results.json").read_text())["device"] == "cpu"


@no_cuda
def test_gpu_check_without_cuda_exits_2_in_one_line(tmp_path, capsys):
    assert main(["gpu-check", "--out", str(tmp_path / "gc.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "CUDA is not available on this machine" in err[0]
    assert not (tmp_path / "gc.json").exists()


@pytest.mark.slow
def test_gpu_check_on_the_cpu_writes_every_figure(tmp_path):
    from posenoise.robustness.gpucheck import gpu_check

    doc = gpu_check(tmp_path / "gc.json", device="cpu", quick=True)
    assert json.loads((tmp_path / "gc.json").read_text())["host"]["device"] == "cpu"
    assert doc["vo_bench"]["device"] == "cpu" and doc["vo_bench"]["loop_sps"] > 0
    assert doc["memory_bench"]["device"] == "cpu"
    s = doc["paper_vo_slice"]
    assert s["image_hw"] == [240, 320] and s["samples_per_s"] > 0 and s["paper_estimate"]["unified_hours"] > 0
    est = s["paper_estimate"]  # per-action: 5P x 150 + 4P x 50 samples against the unified 3P x 150
    assert math.isclose(est["per_action_stages_hours"] / est["unified_hours"], (5 * 150 + 4 * 50) / (3 * 150),
                        rel_tol=0.05)
    assert "skipped" in doc["ddp_nccl"]
    assert doc["cross_device"]["devices"] == ["cpu", "cpu"] and doc["cross_device"]["max_abs_diff"] == 0.0
    from posenoise.robustness.gpucheck import summary_lines

    assert len(summary_lines(doc)) == 5
