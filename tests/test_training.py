"""Training to convergence (posenoise.training.fit): early stopping on a plateau, the best weights
kept, resumption after an interruption; and a resumable stage (StageRunner(..., resumable=True))."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from posenoise.robustness.stages import StageRunner
from posenoise.training import CHECKPOINT, Stopping, TrainingError, fit


class _Scripted:
    """A one-weight model whose 'validation score' is scripted; each epoch sets the weight to the epoch."""

    def __init__(self, scores, fail_at: int | None = None) -> None:
        self.scores, self.fail_at = list(scores), fail_at
        self.model = nn.Linear(1, 1, bias=False)
        self.opt = torch.optim.SGD(self.model.parameters(), lr=0.1)
        self.trained: list[int] = []

    def train_epoch(self, epoch: int) -> dict:
        if epoch == self.fail_at:
            raise KeyboardInterrupt  # the process is stopped in the middle of this epoch
        with torch.no_grad():
            self.model.weight.fill_(float(epoch + 1))
        self.trained.append(epoch)
        return {"train_loss": 1.0 / (epoch + 1)}

    def validate(self) -> dict:
        return {"val_score": self.scores[int(self.model.weight.item()) - 1]}

    def fit(self, tmp_path, stopping, **kw):
        return fit(self.model, self.opt, stopping=stopping, train_epoch=self.train_epoch, validate=self.validate,
                   score="val_score", directory=tmp_path, **kw)


def test_it_stops_on_a_plateau_and_keeps_the_best_weights(tmp_path):
    s = _Scripted([0.1, 0.3, 0.5, 0.4, 0.45, 0.5, 0.2, 0.9, 0.9])
    r = s.fit(tmp_path, Stopping(patience=3, max_epochs=20))
    assert r.best_epoch == 3 and r.best_score == 0.5 and r.stopped_epoch == 6 and r.converged
    assert s.trained == list(range(6))  # epochs 4, 5, 6 did not beat 0.5 (an equal score is no improvement)
    assert s.model.weight.item() == 3.0  # the weights of the best epoch, not of the last
    assert [h["best_epoch"] for h in r.history] == [1, 2, 3, 3, 3, 3]
    assert not (tmp_path / CHECKPOINT).exists()


def test_the_epoch_cap_is_reported_as_not_converged(tmp_path):
    s = _Scripted([0.1, 0.2, 0.3, 0.4])
    r = s.fit(tmp_path, Stopping(patience=2, max_epochs=4))
    assert (r.best_epoch, r.stopped_epoch, r.converged) == (4, 4, False)
    assert r.summary()["at_cap"] is True


def test_min_delta_counts_small_gains_as_a_plateau(tmp_path):
    s = _Scripted([0.50, 0.505, 0.509, 0.6, 0.7])
    r = s.fit(tmp_path, Stopping(patience=2, max_epochs=5, min_delta=0.01))
    assert (r.best_epoch, r.stopped_epoch) == (1, 3)


def test_the_learning_rate_is_reduced_on_a_plateau(tmp_path):
    s = _Scripted([0.1, 0.5, 0.4, 0.4, 0.4, 0.45, 0.3, 0.2])
    r = s.fit(tmp_path, Stopping(patience=5, max_epochs=20, lr_patience=2, lr_factor=0.5))
    assert [h["lr"] for h in r.history] == pytest.approx([0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.025])
    assert (r.best_epoch, r.stopped_epoch) == (2, 7)
    assert s.opt.param_groups[0]["lr"] == pytest.approx(0.025)
    cut = _Scripted([0.1, 0.5, 0.4, 0.4, 0.4, 0.45, 0.3, 0.2], fail_at=5)  # stopped after the first reduction
    with pytest.raises(KeyboardInterrupt):
        cut.fit(tmp_path / "cut", Stopping(patience=5, max_epochs=20, lr_patience=2))
    again = _Scripted([0.1, 0.5, 0.4, 0.4, 0.4, 0.45, 0.3, 0.2])
    assert again.fit(tmp_path / "cut", Stopping(patience=5, max_epochs=20, lr_patience=2)).history == r.history


def test_no_training_stops_before_min_epochs(tmp_path):
    scores = [0.5, 0.1, 0.1, 0.1, 0.1, 0.1, 0.55, 0.6, 0.1, 0.1, 0.1, 0.1, 0.1]  # flat, then a late rise
    early = _Scripted(scores).fit(tmp_path / "a", Stopping(patience=3, max_epochs=13))
    assert (early.best_epoch, early.stopped_epoch) == (1, 4)  # patience alone stops before the rise
    s = _Scripted(scores)
    r = s.fit(tmp_path / "b", Stopping(patience=3, max_epochs=13, min_epochs=7))
    assert (r.best_epoch, r.stopped_epoch, r.converged) == (8, 11, True) and s.model.weight.item() == 8.0
    with pytest.raises(TrainingError, match="min_epochs"):
        Stopping(patience=3, max_epochs=5, min_epochs=6)


def test_an_interrupted_training_resumes_from_its_checkpoint(tmp_path):
    scores = [0.1, 0.3, 0.5, 0.4, 0.45, 0.5, 0.2]
    whole = _Scripted(scores).fit(tmp_path / "whole", Stopping(3, 20))
    s = _Scripted(scores, fail_at=4)
    with pytest.raises(KeyboardInterrupt):
        s.fit(tmp_path / "cut", Stopping(3, 20))
    assert (tmp_path / "cut" / CHECKPOINT).is_file()
    spent = torch.load(tmp_path / "cut" / CHECKPOINT, weights_only=False)["seconds"]
    assert spent > 0
    again = _Scripted(scores)
    r = again.fit(tmp_path / "cut", Stopping(3, 20))
    assert again.trained == [4, 5]  # only the epochs that had not run
    assert r.resumed_from == 4 and r.history == whole.history and r.best_epoch == whole.best_epoch
    assert again.model.weight.item() == 3.0
    # the time of the first run's four epochs is carried over, so a resumed model reports what it cost
    assert r.seconds > spent and r.summary()["fit_seconds"] == round(r.seconds, 2)


def test_a_checkpoint_without_the_time_spent_counts_its_epochs_training_time(tmp_path):
    s = _Scripted([0.1, 0.3, 0.5, 0.4], fail_at=2)
    with pytest.raises(KeyboardInterrupt):
        s.fit(tmp_path, Stopping(3, 20))
    state = torch.load(tmp_path / CHECKPOINT, weights_only=False)
    del state["seconds"]  # as the checkpoints written before the time was kept
    for row, t in zip(state["history"], (10.0, 20.0)):
        row["train_seconds"] = t
    torch.save(state, tmp_path / CHECKPOINT)
    r = _Scripted([0.1, 0.3, 0.5, 0.4]).fit(tmp_path, Stopping(3, 4))
    assert r.resumed_from == 2 and 30.0 <= r.seconds < 31.0


def test_a_checkpoint_of_another_training_is_refused(tmp_path):
    s = _Scripted([0.1, 0.2, 0.3], fail_at=2)
    with pytest.raises(KeyboardInterrupt):
        s.fit(tmp_path, Stopping(3, 20), key={"lr": 1})
    with pytest.raises(TrainingError, match="checkpoint of another training"):
        _Scripted([0.1, 0.2, 0.3]).fit(tmp_path, Stopping(3, 20), key={"lr": 2})
    (tmp_path / CHECKPOINT).write_bytes(b"not a checkpoint")
    with pytest.raises(TrainingError, match="not a readable training checkpoint"):
        _Scripted([0.1]).fit(tmp_path, Stopping(3, 20), key={"lr": 1})


@pytest.mark.parametrize("kw, name", [({"patience": 0, "max_epochs": 3}, "patience"),
                                      ({"patience": 2, "max_epochs": 0}, "max_epochs"),
                                      ({"patience": 2, "max_epochs": 3, "min_delta": -1.0}, "min_delta"),
                                      ({"patience": 2, "max_epochs": 3, "lr_patience": -1}, "lr_patience"),
                                      ({"patience": 2, "max_epochs": 3, "lr_factor": 1.0}, "lr_factor")])
def test_bad_stopping_rules_name_the_parameter(kw, name):
    with pytest.raises(TrainingError) as e:
        Stopping(**kw)
    assert e.value.param == name and f"`{name}`" in str(e.value)


def test_a_resumable_stage_keeps_its_directory_after_an_interruption(tmp_path):
    log: list[str] = []
    r = StageRunner(tmp_path, log=log.append)
    calls = []

    def work(d):
        calls.append((d / "progress.txt").exists())
        (d / "progress.txt").write_text("epoch 1")
        if len(calls) == 1:
            raise KeyboardInterrupt
        (d / "out.txt").write_text("done")

    with pytest.raises(KeyboardInterrupt):
        r.run("train", work, key={"a": 1}, resumable=True)
    r.run("train", work, key={"a": 1}, resumable=True)
    assert calls == [False, True] and any(line.startswith("[resume] train") for line in log)
    assert not (tmp_path / "train" / "stage.started.json").exists()
    r.run("train", work, key={"a": 1}, resumable=True)
    assert len(calls) == 2 and log[-1].startswith("[skip] train")
    # interrupted under another key: started over
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        r.run("other", work, key={"a": 1}, resumable=True)
    r.run("other", work, key={"a": 2}, resumable=True)
    assert calls == [False, False]
