"""The EgoBuffer baselines (posenoise.emqa.egobuffer): the attention's weights, the order (in)variance of
Avg and GRU, the paper's 250-cell output, stitching chunk outputs into a whole map, bad input."""

from __future__ import annotations

import pytest
import torch

from posenoise.datasets.topdown import MapFrame
from posenoise.emqa.egobuffer import EgoBuffer, predict_whole_tour, stitch
from posenoise.emqa.memory import Projection, crop_frame
from posenoise.emqa.qa import QAError, tokens_tensor
from posenoise.emqa.questions import Question
from posenoise.seeding import init_parameters, isolated, torch_generator

C, HW = 6, (12, 12)


def _model(mode: str, out_size: int = 24, seed: int = 0, chunk_steps: int = 20) -> EgoBuffer:
    with isolated():
        net = EgoBuffer(C, mode=mode, out_size=out_size, step_hw=HW, hidden=8, tour_dim=16, question_dim=16,
                        out_dim=16, chunk_steps=chunk_steps)
    init_parameters(net, torch_generator(seed))
    return net.eval()


def _steps(t: int = 5, seed: int = 1) -> torch.Tensor:
    return torch.randn(1, t, C, *HW, generator=torch_generator(seed))


def _q(*questions: Question) -> torch.Tensor:
    return tokens_tensor(list(questions))


@torch.no_grad()
def test_attention_weights_sum_to_one_and_change_with_the_question():
    net = _model("attn")
    steps = _steps().expand(2, -1, -1, -1, -1)
    q = net.question(_q(Question("see", "bed"), Question("last", "chair")))
    weights, _ = net.attention(steps, q)
    assert weights.shape == (2, 5) and bool((weights > 0).all())
    torch.testing.assert_close(weights.sum(1), torch.ones(2), rtol=0, atol=1e-6)
    assert (weights[0] - weights[1]).abs().max() > 1e-4  # the same tour, another question: other weights
    # and the tour vector is the weighted mean of the step vectors
    w, vec = net.attention(steps[:1], q[:1])
    torch.testing.assert_close(net.tour_vector(steps[:1], q[:1]), (w[0, :, None] * vec[0]).sum(0, keepdim=True))


@torch.no_grad()
def test_avg_is_blind_to_the_order_of_the_steps_and_gru_is_not():
    steps, q = _steps(6), _q(Question("see", "bed"))
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    avg, gru = _model("avg"), _model("gru")
    torch.testing.assert_close(avg(steps[:, perm], q), avg(steps, q), rtol=1e-5, atol=1e-6)
    assert (gru(steps[:, perm], q) - gru(steps, q)).abs().max() > 1e-4


@torch.no_grad()
@pytest.mark.parametrize("mode", ["avg", "gru", "attn"])
def test_every_mode_decodes_its_square_and_listens_to_the_question(mode):
    net = _model(mode, out_size=20)  # not a multiple of 32: the centre of 32 x 32 is kept
    out = net(_steps().expand(2, -1, -1, -1, -1), _q(Question("see", "bed"), Question("first", "sofa")))
    assert out.shape == (2, 1, 20, 20)
    assert (out[0] - out[1]).abs().max() > 1e-4


@torch.no_grad()
def test_the_papers_250_cell_output():
    net = _model("avg", out_size=250)
    assert net(_steps(2), _q(Question("see", "bed"))).shape == (1, 1, 250, 250)


def test_stitching_one_chunk_gives_the_chunk_output_and_overlaps_combine_by_mean_or_max():
    parent = MapFrame(0.0, 0.0, 0.5, 6, 8)
    gen = torch_generator(3)
    a, b = torch.rand(4, 4, generator=gen), torch.rand(4, 4, generator=gen)
    fa = MapFrame(1.0, 0.5, 0.5, 4, 4)  # rows 1-4, cols 2-5
    one = stitch(parent, [(fa, a)])
    torch.testing.assert_close(one[1:5, 2:6], a, rtol=0, atol=0)
    assert float(one.sum() - a.sum()) == pytest.approx(0.0, abs=1e-5)  # nothing outside the chunk
    fb = MapFrame(2.0, 1.0, 0.5, 4, 4)  # rows 2-5, cols 4-7: overlaps a on rows 2-4, cols 4-5
    mean, peak = stitch(parent, [(fa, a), (fb, b)]), stitch(parent, [(fa, a), (fb, b)], combine="max")
    torch.testing.assert_close(mean[2:5, 4:6], (a[1:4, 2:4] + b[0:3, 0:2]) / 2)
    torch.testing.assert_close(peak[2:5, 4:6], torch.maximum(a[1:4, 2:4], b[0:3, 0:2]))
    torch.testing.assert_close(mean[5, 4:8], b[3, :])  # b alone
    # a chunk past the map's edge keeps its part inside it
    edge = stitch(parent, [(MapFrame(-1.0, -0.5, 0.5, 4, 4), a)])
    torch.testing.assert_close(edge[0:3, 0:2], a[1:4, 2:4], rtol=0, atol=0)


def _projection(house: MapFrame, frames: int, seed: int = 4) -> Projection:
    gen = torch_generator(seed)
    n = 40
    frame = torch.sort(torch.randint(0, frames, (n,), generator=gen)).values
    r, c = torch.randint(10, 30, (n,), generator=gen), torch.randint(20, 50, (n,), generator=gen)
    return Projection(frame, r * house.cols + c, torch.zeros(n, dtype=torch.int64), torch.zeros(n, dtype=torch.float64),
                      house, frames, (8, 8))


@torch.no_grad()
def test_a_whole_tour_of_one_chunk_is_the_chunk_output_placed_at_its_crop():
    house = MapFrame(-2.0, -1.0, 0.1, 48, 64)
    net, steps, q = _model("gru", out_size=24), _steps(7)[0], _q(Question("see", "bed"))
    proj = _projection(house, 7)
    whole = predict_whole_tour(net, steps, proj, q)
    frame = crop_frame(house, proj, 24)
    r0, c0 = round((frame.z_min - house.z_min) / 0.1), round((frame.x_min - house.x_min) / 0.1)
    assert 0 <= r0 and r0 + 24 <= 48 and 0 <= c0 and c0 + 24 <= 64  # the crop lies inside the house here
    direct = torch.sigmoid(net(steps[None], q))[0, 0]
    torch.testing.assert_close(whole[r0:r0 + 24, c0:c0 + 24], direct, rtol=0, atol=0)
    outside = torch.ones(48, 64, dtype=torch.bool)
    outside[r0:r0 + 24, c0:c0 + 24] = False
    assert float(whole[outside].abs().max()) == 0.0
    # two chunks of 4 + 3 steps: the mean of each chunk's answer where they overlap
    short = _model("gru", out_size=24, chunk_steps=4)
    two = predict_whole_tour(short, steps, proj, q)
    parts = []
    for a, b in ((0, 4), (4, 7)):
        keep = (proj.frame >= a) & (proj.frame < b)
        sub = Projection(proj.frame[keep], proj.cell[keep], proj.pixel[keep], proj.height[keep], house, 7, (8, 8))
        parts.append((crop_frame(house, sub, 24), torch.sigmoid(short(steps[None, a:b], q))[0, 0]))
    torch.testing.assert_close(two, stitch(house, parts), rtol=0, atol=0)


def test_bad_input_names_what_does_not_fit():
    net = _model("gru")
    with pytest.raises(QAError, match=r"\(B, T >= 1, 6, 12, 12\)"):
        net(torch.zeros(1, 3, C, 8, 8), _q(Question("see", "bed")))
    with pytest.raises(QAError, match="decodes 24 x 24 cells; asked for 32 x 32"):
        net.check_output((32, 32))
    net.check_output((24, 24))
    with pytest.raises(QAError, match="unknown EgoBuffer mode 'lstm'"):
        EgoBuffer(C, mode="lstm", out_size=24, step_hw=HW)
    with pytest.raises(QAError, match="has no attention"):
        net.attention(_steps(), torch.zeros(1, 16))
    with pytest.raises(QAError, match="unknown way to combine chunks 'sum'"):
        stitch(MapFrame(0.0, 0.0, 0.5, 4, 4), [], combine="sum")
    with pytest.raises(QAError, match="whole cells"):
        stitch(MapFrame(0.0, 0.0, 0.5, 4, 4), [(MapFrame(0.2, 0.0, 0.5, 2, 2), torch.zeros(2, 2))])
