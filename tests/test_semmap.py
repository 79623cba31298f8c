"""Semantic maps (posenoise.emqa.semmap): decoder shapes, the observed-only loss, the
EgoSemSeg vote, end-to-end gradients, a memory at the wrong cell size."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from posenoise.datasets.render import Camera
from posenoise.datasets.topdown import MapFrame
from posenoise.emqa.memory import project_frames
from posenoise.emqa.semmap import SemanticMapper, SemmapError, SMNetDecoder, egosemseg_map, semmap_loss

CAM = Camera(16, 12, 90.0)
GRID = MapFrame(-4.0, -4.0, 0.1, 80, 80)


def _wall(t: int = 3):
    return project_frames(np.full((t, CAM.height, CAM.width), 2.0, np.float32), np.zeros((t, 3)), CAM, GRID)


def test_decoder_shape_and_channels():
    dec = SMNetDecoder(8).eval()
    assert dec(torch.randn(2, 8, 20, 24)).shape == (2, 13, 20, 24)
    with pytest.raises(SemmapError, match=r"\(B, 8, rows, cols\)"):
        dec(torch.randn(1, 7, 4, 4))


def test_loss_is_cross_entropy_over_observed_cells_only():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(13, 5, 6, generator=g)
    gt = torch.randint(0, 13, (5, 6), generator=g)
    obs = torch.rand(5, 6, generator=g) < 0.5
    ref = torch.stack([F.cross_entropy(logits[:, r, c][None], gt[r, c][None]) for r, c in obs.nonzero().tolist()]).mean()
    torch.testing.assert_close(semmap_loss(logits, gt, obs), ref)
    assert semmap_loss(logits, gt, torch.zeros(5, 6, dtype=torch.bool)) == 0


def test_egosemseg_takes_each_cells_most_frequent_label():
    proj = _wall(3)
    labels = np.zeros((3, CAM.height, CAM.width), np.int64)
    labels[0], labels[1], labels[2] = 4, 7, 7
    out = egosemseg_map(labels, proj)
    cells = torch.unique(proj.cell)
    assert torch.all(out.reshape(-1)[cells] == 7)
    mask = torch.ones(GRID.rows * GRID.cols, dtype=torch.bool)
    mask[cells] = False
    assert torch.all(out.reshape(-1)[mask] == 0)
    labels[2] = 4  # a tie 4 / 7 after two frames of 4: 4 wins (2 votes to 1)
    assert torch.all(egosemseg_map(labels, proj).reshape(-1)[cells] == 4)


def test_mapper_trains_end_to_end_and_refuses_another_cell_size():
    torch.manual_seed(0)
    proj = _wall(3)
    model = SemanticMapper(13, 16, cell_size_m=0.1)
    feats = torch.randn(3, 13, CAM.height, CAM.width)
    logits, mem = model(feats, proj)
    assert logits.shape == (13, GRID.rows, GRID.cols)
    gt = torch.full((GRID.rows, GRID.cols), 3)
    semmap_loss(logits, gt, mem.observed).backward()
    assert model.gru.weight_ih.grad.abs().sum() > 0 and model.decoder.net[0].weight.grad.abs().sum() > 0
    coarse = project_frames(np.full((1, CAM.height, CAM.width), 2.0, np.float32), np.zeros((1, 3)), CAM,
                            MapFrame(-4.0, -4.0, 0.05, 160, 160))
    with pytest.raises(SemmapError, match="trained on 0.1 m cells; the memory is built at 0.05 m"):
        model(torch.randn(1, 13, CAM.height, CAM.width), coarse)
    with pytest.raises(SemmapError, match="13-d features"):
        model(torch.randn(3, 8, CAM.height, CAM.width), proj)
    mean_model = SemanticMapper(13, 99, update="mean", cell_size_m=0.1)
    assert mean_model.memory_dim == 13 and mean_model.gru is None
