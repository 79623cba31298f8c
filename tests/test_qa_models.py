"""QA models (posenoise.emqa.qa): LingUNet shapes and language conditioning, focal loss against
BCE, the question encoder, the SMNetDecoder baseline's temporal selection, bad input."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from posenoise.emqa.qa import (LangOnly, LingUNet, QAError, QuestionEncoder, focal_loss, smnet_decoder_answer,
                                     tokens_tensor)
from posenoise.emqa.questions import Question
from posenoise.datasets.scenes import CATEGORIES


def _two_questions():
    return tokens_tensor([Question("see", "bed"), Question("last", "chair")])


def test_lingunet_output_shape_and_it_listens_to_the_question():
    torch.manual_seed(0)
    net = LingUNet(8, hidden=16, out_dim=32).eval()
    mem = torch.randn(1, 8, 32, 40).expand(2, -1, -1, -1)
    out = net(mem, _two_questions())
    assert out.shape == (2, 1, 32, 40)
    assert (out[0] - out[1]).abs().max() > 1e-4  # same memory, different questions: different answers


def test_lingunet_with_zeroed_language_kernels_ignores_the_question():
    torch.manual_seed(0)
    net = LingUNet(8, hidden=16, out_dim=32).eval()
    with torch.no_grad():
        for k in net.kernels:
            k.weight.zero_()
            k.bias.zero_()
    mem = torch.randn(1, 8, 32, 32).expand(2, -1, -1, -1)
    out = net(mem, _two_questions())
    torch.testing.assert_close(out[0], out[1], rtol=0, atol=0)
    # and then it ignores the memory too: every path to the output went through a kernel
    torch.testing.assert_close(out[0], net(torch.randn(1, 8, 32, 32), _two_questions()[:1])[0], rtol=0, atol=0)


def test_temporal_channels_and_langonly_ignores_the_memory():
    torch.manual_seed(0)
    net = LingUNet(8, hidden=16, out_dim=32, temporal=True, temporal_segments=20)
    assert net.in_channels == 28
    assert net(torch.randn(1, 28, 16, 16), _two_questions()[:1]).shape == (1, 1, 16, 16)
    lo = LangOnly(8, hidden=16, out_dim=32).eval()
    q = _two_questions()[:1]
    torch.testing.assert_close(lo(torch.randn(1, 8, 16, 16), q), lo(torch.randn(1, 8, 16, 16), q), rtol=0, atol=0)


def test_langonly_with_coordinates_learns_where_answers_lie_and_on_a_zero_memory_cannot():
    from posenoise.seeding import init_parameters, isolated, torch_generator

    yy, xx = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    target = (((yy - 7.5) ** 2 + (xx - 7.5) ** 2) < 16).float()[None, None]  # a disc in the crop's centre
    q, mem = tokens_tensor([Question("see", "bed")]), torch.zeros(1, 4, 16, 16)
    iou = {}
    for prior in ("coords", "none"):
        with isolated():
            m = LangOnly(4, prior=prior, hidden=8, out_dim=8)
        init_parameters(m, torch_generator(0))
        opt = torch.optim.Adam(m.parameters(), lr=3e-2)
        for _ in range(50):
            opt.zero_grad()
            F.binary_cross_entropy_with_logits(m(mem, q), target).backward()
            opt.step()
        with torch.no_grad():
            p, t = torch.sigmoid(m(mem, q)) >= 0.5, target.bool()
        iou[prior] = float((p & t).sum() / (p | t).sum())
    # measured 1.0 and 0.0 (the zero memory's output is flat but for the borders: no cell reaches 0.5)
    assert iou["coords"] > 0.9 and iou["none"] < 0.5, iou
    assert LangOnly(4, hidden=8, out_dim=8, temporal=True).net.in_channels == 2  # the bits are memory: not read
    with pytest.raises(QAError, match="unknown LangOnly prior 'mean'"):
        LangOnly(4, prior="mean")


def test_langonly_and_egobuffer_records_round_trip(tmp_path):
    from posenoise.config import QAConfig
    from posenoise.emqa.qa_train import load_qa_model, new_qa_model, save_qa_model

    qa = QAConfig(hidden=8, out_dim=16, question_dim=16)
    mem, q = torch.randn(1, 4, 16, 16, generator=torch.Generator().manual_seed(2)), _two_questions()[:1]
    buffer = {"out_size": 16, "step_side": 8, "chunk_steps": 5}
    for kind, kw, x in (("langonly", {}, mem), ("egobuffer-gru", {"buffer": buffer}, torch.rand(1, 5, 4, 8, 8))):
        m = new_qa_model(kind, 4, qa=qa, temporal=False, segments=20, seed=3, cell_size_m=0.1, **kw).eval()
        save_qa_model(m, tmp_path / kind / "model.pt", kind=kind, qa=qa, temporal=False, segments=20, memory_dim=4,
                      cell_size_m=0.1, **kw)
        back, rec = load_qa_model(tmp_path / kind, kind=kind)
        with torch.no_grad():
            torch.testing.assert_close(back(x, q), m(x, q), rtol=0, atol=0)
        assert rec.get("prior") == ("coords" if kind == "langonly" else None) and rec.get("buffer") == kw.get("buffer")
        # fine-tuning resumes from it; a model of other sizes is refused, naming them
        new_qa_model(kind, 4, qa=qa, temporal=False, segments=20, seed=4, cell_size_m=0.1, init=tmp_path / kind, **kw)
        with pytest.raises(Exception, match="cell_size_m"):
            new_qa_model(kind, 4, qa=qa, temporal=False, segments=20, seed=4, cell_size_m=0.2, init=tmp_path / kind,
                         **kw)


def test_focal_loss_equals_bce_at_gamma_zero_and_down_weights_easy_cells():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 1, 8, 8, generator=g) * 3
    target = (torch.rand(2, 1, 8, 8, generator=g) < 0.3).float()
    bce = F.binary_cross_entropy_with_logits(logits, target)
    torch.testing.assert_close(focal_loss(logits, target, gamma=0.0), bce)
    assert focal_loss(logits, target, gamma=2.0) < bce
    # by hand at one cell: -(1 - p)^2 log p for a positive
    x, t = torch.tensor([[0.7]]), torch.tensor([[1.0]])
    p = torch.sigmoid(x)
    torch.testing.assert_close(focal_loss(x, t), (-(1 - p) ** 2 * torch.log(p)).mean())


def test_question_encoder_is_unit_norm_and_padding_does_not_matter():
    torch.manual_seed(0)
    enc = QuestionEncoder(64).eval()
    t = tokens_tensor([Question("see", "bed")])
    padded = torch.cat([t, torch.zeros(1, 3, dtype=torch.int64)], 1)
    e = enc(t)
    torch.testing.assert_close(e.norm(dim=-1), torch.ones(1))
    torch.testing.assert_close(enc(padded), e)
    assert len({tuple(enc(tokens_tensor([Question(k, c)]))[0].tolist()) for k in ("see", "first") for c in CATEGORIES}) == 24


def test_smnet_decoder_answer_selects_the_first_and_last_segments():
    bed = CATEGORIES.index("bed") + 1
    sem = torch.tensor([[bed, bed, 0, bed]])
    temporal = torch.zeros(4, 1, 4, dtype=torch.bool)
    temporal[1, 0, 0] = True  # cell 0 seen in segment 1
    temporal[3, 0, 1] = True  # cell 1 seen in segment 3
    temporal[1, 0, 3] = temporal[2, 0, 3] = True  # cell 3 seen in segments 1 and 2
    assert smnet_decoder_answer(sem, temporal, Question("see", "bed")).tolist() == [[True, True, False, True]]
    assert smnet_decoder_answer(sem, temporal, Question("first", "bed")).tolist() == [[True, False, False, True]]
    assert smnet_decoder_answer(sem, temporal, Question("last", "bed")).tolist() == [[False, True, False, False]]
    assert not smnet_decoder_answer(sem, temporal, Question("see", "sofa")).any()


def test_qa_bad_input():
    net = LingUNet(8, hidden=16, out_dim=32)
    with pytest.raises(QAError, match=r"\(B, 8, rows, cols\)"):
        net(torch.randn(1, 9, 16, 16), _two_questions()[:1])
    with pytest.raises(QAError, match="divisible by 8"):
        net(torch.randn(1, 8, 20, 16), _two_questions()[:1])
    with pytest.raises(QAError, match="2 questions for 1"):
        net(torch.randn(1, 8, 16, 16), _two_questions())
    with pytest.raises(QAError, match="differ in shape"):
        focal_loss(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2, 3))
