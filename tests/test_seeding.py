"""Seeding without globals: generators own every random stream of a training."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from posenoise.config import seed_stream
from posenoise.seeding import Dropout, SeedingError, init_parameters, torch_generator, use_generator
from posenoise.vo.checkpoints import MODEL_FORMAT, load_archive
from posenoise.vo.model import VOModel
from posenoise.vo.train import TrainSettings, train_stage

TINY = dict(spec="emqa", image_hw=(32, 32), train_pairs=12, val_pairs=6, epochs=2, batch_size=8, houses=2, seed=1)


def test_generators_from_seeds_and_seed_sequences():
    a, b = torch_generator(3), torch_generator(3)
    assert torch.equal(torch.rand(5, generator=a), torch.rand(5, generator=b))
    s = seed_stream(0, "x")
    assert torch.equal(torch.rand(5, generator=torch_generator(s)), torch.rand(5, generator=torch_generator(s)))
    assert not torch.equal(torch.rand(5, generator=torch_generator(seed_stream(0, "x"))),
                           torch.rand(5, generator=torch_generator(seed_stream(0, "y"))))


def test_init_parameters_draws_pytorchs_default_distributions():
    lin, conv = nn.Linear(400, 300), nn.Conv2d(16, 32, 3)
    rnn, emb, norm = nn.GRUCell(64, 100), nn.Embedding(50, 8, padding_idx=0), nn.GroupNorm(4, 32)
    g = torch_generator(0)
    for m in (lin, conv, rnn, emb, norm):
        init_parameters(m, g)
    # U(-b, b) with b = 1 / sqrt(fan_in): max |w| <= b and std = b / sqrt(3) (sample of 120 000)
    for w, fan_in in ((lin.weight, 400), (conv.weight, 16 * 9)):
        b = 1 / math.sqrt(fan_in)
        assert w.abs().max() <= b and float(w.detach().std()) == pytest.approx(b / math.sqrt(3), rel=0.02)
    assert lin.bias.abs().max() <= 1 / math.sqrt(400)
    assert all(p.abs().max() <= 1 / math.sqrt(100) for p in rnn.parameters())
    assert float(emb.weight[1:].detach().std()) == pytest.approx(1.0, rel=0.1) and torch.all(emb.weight[0] == 0)
    assert torch.all(norm.weight == 1) and torch.all(norm.bias == 0)


def test_init_parameters_refuses_a_layer_it_has_no_rule_for():
    class Odd(nn.Module):
        def __init__(self):
            super().__init__()
            self.scale = nn.Parameter(torch.ones(3))

    with pytest.raises(SeedingError, match="no initialisation rule for Odd"):
        init_parameters(nn.Sequential(nn.Linear(2, 2), Odd()), torch_generator(0))


def test_init_and_dropout_ignore_and_keep_the_global_generator():
    torch.manual_seed(1)
    before = torch.get_rng_state()
    a = VOModel((32, 32), generator=torch_generator(5))
    initial = {k: v.clone() for k, v in a.state_dict().items()}  # (a training forward updates the normaliser)
    use_generator(a, torch_generator(6))
    a.train()
    x = torch.rand(4, 8, 32, 32, generator=torch_generator(7))
    out_a = a(x).delta
    assert torch.equal(torch.get_rng_state(), before)  # nothing drew from the global generator
    torch.manual_seed(2)
    torch.rand(100)  # another global state
    b = VOModel((32, 32), generator=torch_generator(5))
    use_generator(b, torch_generator(6))
    b.train()
    assert all(torch.equal(initial[k], v) for k, v in b.state_dict().items())
    assert torch.equal(b(x).delta, out_a)  # same weights, same dropout masks


def test_dropout_zeroes_p_and_scales_the_rest():
    d = Dropout(0.25)
    d.generator = torch_generator(0)
    x = torch.ones(200_000)
    y = d.train()(x)
    zero = float((y == 0).double().mean())
    assert zero == pytest.approx(0.25, abs=0.005) and torch.allclose(y[y != 0], torch.full((1,), 1 / 0.75))
    assert torch.equal(d.eval()(x), x)
    with pytest.raises(SeedingError):
        Dropout(1.0)


def _weights(result) -> dict[str, torch.Tensor]:
    return load_archive(result.models["forward"], fmt=MODEL_FORMAT, version=1, what="model")["state_dict"]


def test_two_trainings_in_one_process_do_not_disturb_each_other(tmp_path):
    s = TrainSettings(stage="forward", **TINY)
    torch.manual_seed(0)
    alone = _weights(train_stage(s, tmp_path / "a", progress=False))

    def meddle(epoch: int, step: int) -> None:  # another training drawing from the global generator
        torch.manual_seed(1000 + step)
        torch.rand(1000)
        np.random.seed(step)

    torch.manual_seed(99)
    disturbed = _weights(train_stage(s, tmp_path / "b", progress=False, on_step=meddle))
    assert alone.keys() == disturbed.keys()
    for k in alone:
        assert torch.equal(alone[k], disturbed[k]), k
