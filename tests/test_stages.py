"""Resumable stages (posenoise.robustness.stages): skip, redo on a changed key, a truncated file, a kill."""

from __future__ import annotations

import json
import time

import pytest

from posenoise.robustness.stages import STAGE_FILE, StageBusy, StageError, StageRunner, read_stage


def _writer(calls: list, text: str = "hello"):
    def fn(d):
        calls.append(d.name)
        (d / "out.txt").write_text(text)
        (d / "sub").mkdir()
        (d / "sub" / "more.bin").write_bytes(b"\0" * 100)
        (d / "frames").mkdir()
        (d / "frames" / "cache.npz").write_bytes(b"cache")  # caches are not outputs
    return fn


def test_complete_stage_is_skipped_and_a_new_key_redoes_it(tmp_path):
    log: list[str] = []
    r = StageRunner(tmp_path, log=log.append)
    calls: list = []
    r.run("a", _writer(calls), key={"epochs": 1})
    doc = json.loads((tmp_path / "a" / STAGE_FILE).read_text())
    assert set(doc["files"]) == {"out.txt", "sub/more.bin"} and doc["files"]["out.txt"][0] == 5
    r.run("a", _writer(calls), key={"epochs": 1})
    assert calls == ["a"] and log[-1].startswith("[skip] a")
    r.run("a", _writer(calls), key={"epochs": 2})
    assert calls == ["a", "a"] and "configuration or inputs changed" in log[-2]
    assert r.timings["a"]["skipped"] is False


@pytest.mark.parametrize("damage, reason", [
    (lambda d: (d / "out.txt").write_text("hel"), "truncated"),
    (lambda d: (d / "out.txt").write_text("HELLO"), "changed since the stage ran"),
    (lambda d: (d / "sub" / "more.bin").unlink(), "sub/more.bin is missing"),
    (lambda d: (d / STAGE_FILE).write_text("{"), "incomplete"),
])
def test_damaged_outputs_are_detected_and_redone(tmp_path, damage, reason):
    log: list[str] = []
    r = StageRunner(tmp_path, log=log.append)
    calls: list = []
    r.run("a", _writer(calls))
    (tmp_path / "a" / "stale.txt").write_text("left from the damaged run")
    damage(tmp_path / "a")
    r.run("a", _writer(calls))
    assert calls == ["a", "a"]
    assert any(line.startswith("[redo] a") and reason in line for line in log), log
    assert (tmp_path / "a" / "out.txt").read_text() == "hello"
    assert not (tmp_path / "a" / "stale.txt").exists()  # the directory was cleared, not reused


def test_an_interrupted_stage_leaves_no_stage_file_and_is_redone(tmp_path):
    r = StageRunner(tmp_path, log=lambda s: None)

    def crash(d):
        (d / "half.txt").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        r.run("a", crash)
    assert (tmp_path / "a" / "half.txt").exists() and not (tmp_path / "a" / STAGE_FILE).exists()
    calls: list = []
    r.run("a", _writer(calls))
    assert calls == ["a"] and not (tmp_path / "a" / "half.txt").exists()


def test_dependencies_invalidate_only_on_changed_bytes(tmp_path):
    r = StageRunner(tmp_path, log=lambda s: None)
    up, down = [], []
    r.run("up", _writer(up, "v1"))
    r.run("down", _writer(down), deps=["up"])
    r.run("up", _writer(up, "v1"), key="same bytes, new key")  # redone, identical output
    r.run("down", _writer(down), deps=["up"])
    assert down == ["down"]
    r.run("up", _writer(up, "v2"), key="new bytes")
    r.run("down", _writer(down), deps=["up"])
    assert down == ["down", "down"]
    with pytest.raises(StageError, match="has not run"):
        r.run("other", _writer([]), deps=["missing"])


def test_adopt_copies_an_outside_directory_and_recopies_on_change(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "a.json").write_text("1")
    r = StageRunner(tmp_path / "root", log=lambda s: None)
    d = r.adopt("inputs/x", src)
    assert (d / "a.json").read_text() == "1"
    before = (d / STAGE_FILE).read_text()
    r.adopt("inputs/x", src)
    assert (d / STAGE_FILE).read_text() == before
    (src / "a.json").write_text("22")
    r.adopt("inputs/x", src)
    assert (d / "a.json").read_text() == "22"
    with pytest.raises(StageError, match="no such directory"):
        r.adopt("inputs/y", tmp_path / "nope")


def test_a_stage_that_writes_nothing_fails_and_a_file_root_is_refused(tmp_path):
    r = StageRunner(tmp_path / "root", log=lambda s: None)
    with pytest.raises(StageError, match="wrote no files"):
        r.run("empty", lambda d: None)
    (tmp_path / "file").write_text("x")
    with pytest.raises(StageError, match="not a directory"):
        StageRunner(tmp_path / "file")


def _weights_writer(calls: list, text: str = "w"):
    def fn(d):
        calls.append(d.name)
        (d / "results.json").write_text("{}")
        (d / "model.pt").write_text(text)
    return fn


def test_a_record_keeps_finished_stages_without_their_weights(tmp_path):
    from posenoise.robustness.stages import export_record, import_record

    run, rec = tmp_path / "run", tmp_path / "rec"
    r = StageRunner(run, log=lambda s: None)
    r.run("m/a", _weights_writer([]), key=1)
    (run / "report.md").write_text("report")
    (run / "cache" / "frames").mkdir(parents=True)
    (run / "cache" / "frames" / "x.npz").write_text("cache")
    (run / "m" / "b").mkdir()  # an unfinished stage: not part of the record
    (run / "m" / "b" / "stage.started.json").write_text("{}")
    (run / "m" / "b" / "log.csv").write_text("epoch\n")
    assert export_record(run, rec) == ["m/a/results.json", "m/a/stage.json", "report.md"]
    assert not (rec / "m" / "a" / "model.pt").exists() and not (rec / "m" / "b").exists()
    # the record is complete as a record, not as a stage; a missing result is not forgiven
    fresh = StageRunner(tmp_path / "new", log=lambda s: None)
    assert import_record(rec, fresh.root) == ["m/a/results.json", "m/a/stage.json", "report.md"]
    assert fresh.complete("m/a", 1, record=True) and not fresh.complete("m/a", 1)
    assert not fresh.complete("m/a", 2, record=True)
    assert "model.pt is missing" in fresh.check("m/a", fresh.key_hash("m/a", 1))
    calls: list = []
    log: list[str] = []
    fresh.log = log.append
    recorded = (fresh.root / "m" / "a" / STAGE_FILE).read_text()
    fresh.run("m/a", _weights_writer(calls), key=1)  # its weights are needed: rebuilt beside the record
    assert calls == [".restore-a"] and fresh.complete("m/a", 1) and "identical to the record" in log[-1]
    assert (fresh.root / "m" / "a" / STAGE_FILE).read_text() == recorded  # the same stage as before
    assert not (fresh.root / "m" / ".restore-a").exists()
    # rebuilt weights with other bytes are another stage: it replaces the record
    other = StageRunner(tmp_path / "other", log=log.append)
    import_record(rec, other.root)
    other.run("m/a", _weights_writer([], "other weights"), key=1)
    assert "differ from the record" in log[-2] and (other.root / "m" / "a" / "model.pt").read_text() == "other weights"
    assert other.complete("m/a", 1) and (other.root / "m" / "a" / STAGE_FILE).read_text() != recorded
    # a stage finished here is never overwritten by the record, and the files outside stages only fill gaps
    (fresh.root / "report.md").write_text("mine")
    import_record(rec, fresh.root)
    assert (fresh.root / "m" / "a" / "model.pt").exists() and (fresh.root / "report.md").read_text() == "mine"
    (fresh.root / "m" / "a" / "results.json").unlink()
    assert not fresh.complete("m/a", 1, record=True)


def test_a_stage_killed_while_it_runs_is_left_out_of_the_record(tmp_path):
    from posenoise.robustness.stages import export_record

    r = StageRunner(tmp_path / "run", log=lambda s: None)

    def crash(d):
        (d / "partial.json").write_text("{}")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        r.run("eval/a", crash)  # not resumable: still marked as a stage while it runs
    assert export_record(r.root, tmp_path / "rec") == []


def test_a_record_is_refused_in_or_around_the_run(tmp_path):
    from posenoise.robustness.stages import export_record, import_record

    r = StageRunner(tmp_path / "run", log=lambda s: None)
    r.run("a", _weights_writer([]))
    for bad in (tmp_path / "run", tmp_path / "run" / "rec", tmp_path):
        with pytest.raises(StageError, match="beside the run directory"):
            export_record(r.root, bad)
    (tmp_path / "file").write_text("x")
    with pytest.raises(StageError, match="not a directory"):
        import_record(tmp_path / "file", r.root)
    assert import_record(tmp_path / "none", r.root) == []


# ----------------------------------------------------------------------------------------------
# Stage locks: two processes on one directory
# ----------------------------------------------------------------------------------------------

_HOLDER = """
import sys, time
from pathlib import Path
from posenoise.robustness.stages import StageRunner
root, hold = Path(sys.argv[1]), float(sys.argv[2])
def work(d):
    (root / "started").write_text("1")
    time.sleep(hold)
    (d / "out.txt").write_text("from the holder")
StageRunner(root, log=lambda line: None).run("a/b", work, key={"k": 1})
"""


def _holder(root, hold_s: float):
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(root), str(hold_s)])
    deadline = time.monotonic() + 60
    while not (root / "started").exists():
        assert p.poll() is None and time.monotonic() < deadline, "the holder did not start its stage"
        time.sleep(0.02)
    return p


def test_a_stage_held_by_another_process_is_refused_naming_the_holder(tmp_path):
    import socket

    p = _holder(tmp_path, 30)
    try:
        ran = []
        with pytest.raises(StageBusy, match=rf"stage 'a/b' is being run by {socket.gethostname()} pid {p.pid} since"):
            StageRunner(tmp_path, log=lambda line: None).run("a/b", ran.append, key={"k": 1})
        assert ran == [] and not (tmp_path / "a/b/stage.json").exists()
    finally:
        p.kill()
        p.wait()


def test_a_waiting_claimant_finds_the_stage_done_by_the_holder(tmp_path):
    p = _holder(tmp_path, 1.0)
    ran, lines = [], []
    d = StageRunner(tmp_path, log=lines.append, busy="wait", poll_s=0.05).run("a/b", ran.append, key={"k": 1})
    assert p.wait() == 0
    assert ran == [] and (d / "out.txt").read_text() == "from the holder"
    assert any(line.startswith("[skip] a/b") for line in lines)


def test_a_killed_holder_leaves_no_lock(tmp_path):
    import signal

    p = _holder(tmp_path, 30)
    p.send_signal(signal.SIGKILL)
    p.wait()
    d = StageRunner(tmp_path, log=lambda line: None).run("a/b", lambda d: (d / "x").write_text("mine"), key={"k": 1},
                                                         resumable=True)
    assert (d / "x").read_text() == "mine" and read_stage(d) is not None


def test_where_a_study_computes_is_in_its_keys_off_the_cpu_only(tmp_path):
    from posenoise.robustness.stages import runner_for

    cpu = runner_for(tmp_path, "cpu", log=lambda line: None)
    assert cpu.where == "" and cpu.key_hash("a", {"k": 1}) == StageRunner(tmp_path).key_hash("a", {"k": 1})
    gpu = StageRunner(tmp_path, where="cuda:autocast bfloat16")
    assert gpu.key_hash("a", {"k": 1}) != cpu.key_hash("a", {"k": 1})


def test_tensorboard_events_are_neither_outputs_nor_record(tmp_path):
    from posenoise.robustness.stages import export_record

    def fn(d):
        (d / "model" / "tensorboard").mkdir(parents=True)
        (d / "model" / "tensorboard" / "events.out.tfevents.1.host.2").write_bytes(b"x")
        (d / "model" / "log.csv").write_text("epoch\n1\n")

    d = StageRunner(tmp_path / "run", log=lambda line: None).run("s", fn)
    assert set(read_stage(d)["files"]) == {"model/log.csv"}
    copied = export_record(tmp_path / "run", tmp_path / "record")
    assert "s/model/log.csv" in copied and not any("tensorboard" in c for c in copied)


def test_stage_names_never_share_a_lock(tmp_path):
    """'a/b' is held by another process; 'a--b' (once the same lock file) is free."""
    p = _holder(tmp_path, 30)
    try:
        d = StageRunner(tmp_path, log=lambda line: None).run("a--b", lambda d: (d / "x").write_text("1"))
        assert read_stage(d) is not None
    finally:
        p.kill()
        p.wait()


def test_a_record_never_replaces_a_stage_another_process_runs(tmp_path):
    from posenoise.robustness.stages import import_record

    record = tmp_path / "record"
    StageRunner(record, log=lambda line: None).run("a/b", lambda d: (d / "out.txt").write_text("recorded"), key={"k": 1})
    root = tmp_path / "run"
    root.mkdir()
    p = _holder(root, 30)  # runs a/b in root: unfinished there, under its lock
    try:
        with pytest.raises(StageBusy, match="stage 'a/b' is being run by"):
            import_record(record, root)
        assert (root / "a/b/stage.started.json").exists()  # the running stage's directory is untouched
    finally:
        p.kill()
        p.wait()
