"""The VO model (posenoise.vo.model) and its losses and augmentations (posenoise.vo.losses)."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from posenoise.datasets.agent import Action
from posenoise.errors import PosenoiseError
from posenoise.geometry import compose, inverse
from posenoise.vo.losses import (
    gaussian_nll_loss,
    mirror_pairs,
    position_consistency_loss,
    regression_loss,
    rotation_consistency_loss,
    se2_inverse,
    swap_pairs,
)
from posenoise.vo.model import (
    RunningNormalizer,
    VOError,
    VOModel,
    backbone_output_hw,
    compression_channels,
    make_input,
    vo_resnet18_full,
    vo_resnet18_half,
)

FWD, LEFT, RIGHT = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT)


def _batch(b: int = 4, h: int = 32, w: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 8, h, w, generator=g)


def _deltas(seed: int = 0, b: int = 4) -> torch.Tensor:
    """Small VO-like deltas: |dx|, |dz| < 0.3 m, |dyaw| < 0.6 rad, float64."""
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.uniform([-0.3, -0.3, -0.6], [0.3, 0.3, 0.6], size=(b, 3)))


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


def test_fixed_seed_gives_the_same_output():
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        model = vo_resnet18_half((32, 32)).eval()
        with torch.no_grad():
            outs.append(model(_batch()).delta)
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=0)


@pytest.mark.parametrize("hw", [(32, 32), (48, 64), (64, 64), (72, 96)])
def test_output_shapes_and_flat_size(hw):
    torch.manual_seed(0)
    model = vo_resnet18_half(hw)
    out = model(_batch(4, *hw))
    assert out.delta.shape == (4, 3) and out.delta.dtype == torch.float32
    assert out.logvar is None
    h, w = backbone_output_hw(hw)
    assert (h, w) == (math.ceil(hw[0] / 32), math.ceil(hw[1] / 32))
    assert model.features(_batch(2, *hw)).shape == (2, compression_channels(hw), h, w)
    assert 2048 / 1.5 <= model.flat_size <= 2048 * 1.5
    assert model.flat_size == compression_channels(hw) * h * w


def test_backbone_widths_half_and_full():
    half, full = vo_resnet18_half((32, 32)), vo_resnet18_full((32, 32))
    assert half.backbone.conv1.in_channels == 8 and half.backbone.conv1.kernel_size == (7, 7)
    assert half.backbone.conv1.stride == (2, 2)
    assert [half.backbone.layer1[0].conv1.out_channels, half.backbone.out_channels] == [32, 256]
    assert full.backbone.out_channels == 512
    assert half.backbone.norm1.num_groups == 16
    assert isinstance(half.compression[1], torch.nn.GroupNorm) and half.compression[1].num_groups == 1


def test_norm_layer_is_passed_in():
    model = VOModel((32, 32), norm_layer=lambda c: torch.nn.GroupNorm(8, c))
    assert all(m.num_groups == 8 for m in model.backbone.modules() if isinstance(m, torch.nn.GroupNorm))


def test_gradients_reach_the_input():
    torch.manual_seed(0)
    model = vo_resnet18_half((32, 32))
    x = _batch().requires_grad_(True)
    model(x).delta.sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_logvar_head_outputs_six_values():
    torch.manual_seed(0)
    model = vo_resnet18_half((48, 64), predict_logvar=True)
    out = model(_batch(4, 48, 64))
    assert model.head[-1].out_features == 6
    assert out.delta.shape == (4, 3) and out.logvar.shape == (4, 3)


def test_output_init_is_scaled_by_the_gain_and_starts_at_the_bias():
    x = _batch(6, 32, 32)
    outs = {}
    for gain in (1.0, 0.01):
        torch.manual_seed(3)
        model = VOModel((32, 32), output_gain=gain).eval()
        if gain == 0.01:
            model.set_output_bias([0.01, -0.1, 0.02])
        with torch.no_grad():
            outs[gain] = model(x).delta
    # same draws, the orthogonal weight scaled by the gain: the output about the bias scales with it
    torch.testing.assert_close(outs[0.01] - torch.tensor([0.01, -0.1, 0.02]), 0.01 * outs[1.0], rtol=1e-4, atol=1e-6)
    assert outs[1.0].abs().mean() > 0.05  # gain 1 starts far from targets of a few centimetres
    model = VOModel((32, 32))
    with pytest.raises(VOError, match="finite"):
        model.set_output_bias([0.0, float("nan"), 0.0])
    with pytest.raises(VOError, match="triple"):
        model.set_output_bias([0.0, 0.1])
    with pytest.raises(VOError, match="output_gain"):
        VOModel((32, 32), output_gain=0.0)


def test_user_errors():
    with pytest.raises(VOError, match="too small"):
        vo_resnet18_half((16, 64))
    model = vo_resnet18_half((32, 32))
    with pytest.raises(VOError, match="built for"):
        model(_batch(2, 64, 64))
    with pytest.raises(VOError, match=r"\(B, 8, H, W\)"):
        model(torch.rand(2, 6, 32, 32))
    assert issubclass(VOError, PosenoiseError) and issubclass(VOError, ValueError)


def test_make_input_layout_and_scaling():
    rng = np.random.default_rng(0)
    rgb_t, rgb_tp1 = (rng.integers(0, 256, size=(2, 5, 7, 3), dtype=np.uint8) for _ in range(2))
    depth_t = rng.uniform(0, 12, size=(2, 5, 7)).astype(np.float32)
    depth_tp1 = depth_t.copy()
    depth_tp1[0, 0, 0] = np.nan
    x = make_input(rgb_t, depth_t, torch.from_numpy(rgb_tp1), depth_tp1)
    assert x.shape == (2, 8, 5, 7) and x.dtype == torch.float32
    np.testing.assert_allclose(x[:, :3].numpy(), rgb_t.transpose(0, 3, 1, 2) / 255.0, rtol=1e-6)
    np.testing.assert_allclose(x[:, 3].numpy(), np.clip(depth_t / 10.0, 0, 1), rtol=1e-6)
    np.testing.assert_allclose(x[:, 4:7].numpy(), rgb_tp1.transpose(0, 3, 1, 2) / 255.0, rtol=1e-6)
    assert x[0, 7, 0, 0] == 0.0 and float(x.max()) <= 1.0
    with pytest.raises(VOError, match="uint8"):
        make_input(rgb_t.astype(np.float32), depth_t, rgb_tp1, depth_tp1)
    with pytest.raises(VOError, match="depth_t"):
        make_input(rgb_t, depth_t[:, :4], rgb_tp1, depth_tp1)


# --------------------------------------------------------------------------------------------
# Running normaliser
# --------------------------------------------------------------------------------------------


def test_normalizer_statistics_match_numpy_and_freeze_in_eval():
    rng = np.random.default_rng(1)
    norm = RunningNormalizer(3).train()
    batches = [rng.normal(loc=[1.0, -2.0, 5.0], scale=[0.5, 2.0, 3.0], size=(n, 4, 5, 3)).transpose(0, 3, 1, 2)
               for n in (2, 5, 1, 3)]
    for b in batches:
        norm(torch.from_numpy(np.ascontiguousarray(b)).float())
    all_px = np.concatenate([b.astype(np.float32).transpose(1, 0, 2, 3).reshape(3, -1) for b in batches], axis=1)
    np.testing.assert_allclose(norm.mean.numpy(), all_px.astype(np.float64).mean(axis=1), atol=1e-5)
    np.testing.assert_allclose(norm.var.numpy(), all_px.astype(np.float64).var(axis=1), atol=1e-5)
    assert int(norm.count) == all_px.shape[1]

    norm.eval()
    frozen = norm.state_dict()
    frozen = {k: v.clone() for k, v in frozen.items()}
    x = torch.from_numpy(np.ascontiguousarray(batches[0])).float() * 10
    y = norm(x)
    for k, v in norm.state_dict().items():
        torch.testing.assert_close(v, frozen[k], rtol=0, atol=0)
    expected = (x.double() - norm.mean[None, :, None, None]) / torch.sqrt(norm.var + norm.eps)[None, :, None, None]
    torch.testing.assert_close(y, expected.float(), rtol=1e-5, atol=1e-5)


def test_normalizer_lives_in_the_checkpoint():
    torch.manual_seed(0)
    model = vo_resnet18_half((32, 32)).train()
    model(_batch(4, seed=1) * 3 + 1)
    assert {"normalizer.mean", "normalizer.var", "normalizer.count"} <= set(model.state_dict())
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    torch.manual_seed(99)
    restored = vo_resnet18_half((32, 32))
    restored.load_state_dict(torch.load(buf, weights_only=True))
    torch.testing.assert_close(restored.normalizer.mean, model.normalizer.mean, rtol=0, atol=0)
    torch.testing.assert_close(restored.normalizer.var, model.normalizer.var, rtol=0, atol=0)
    model.eval(), restored.eval()
    x = _batch(2, seed=2)
    with torch.no_grad():
        torch.testing.assert_close(restored(x).delta, model(x).delta, rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------------


def test_regression_loss_by_hand():
    pred = torch.tensor([[0.0, -0.25, 0.1], [0.1, -0.2, 0.0]])
    target = torch.tensor([[0.0, -0.25, 0.0], [0.0, -0.25, 0.0]])
    # per-axis batch MSE: x (0 + 0.01) / 2, z (0 + 0.0025) / 2, yaw (0.01 + 0) / 2; summed = 0.01125
    assert float(regression_loss(pred, target)) == pytest.approx(0.01125, rel=1e-6)


def test_gaussian_nll_by_hand_and_against_torch():
    pred = torch.tensor([[0.1, -0.2, 0.05], [0.0, -0.3, -0.1]])
    target = torch.tensor([[0.0, -0.25, 0.0], [0.0, -0.25, 0.0]])
    logvar = torch.tensor([[-1.0, 0.0, 0.5], [-2.0, 1.0, 0.0]])
    by_hand = sum(
        0.5 * (logvar[b, k] + (pred[b, k] - target[b, k]) ** 2 / math.exp(logvar[b, k])) for b in range(2) for k in range(3)
    ) / 2
    nll = gaussian_nll_loss(pred, logvar, target)
    assert float(nll) == pytest.approx(float(by_hand), rel=1e-6)
    ref = 3 * F.gaussian_nll_loss(pred, target, logvar.exp(), reduction="mean")
    assert float(nll) == pytest.approx(float(ref), rel=1e-6)
    # unit variance: half the regression loss
    assert float(gaussian_nll_loss(pred, torch.zeros_like(pred), target)) == pytest.approx(
        0.5 * float(regression_loss(pred, target)), rel=1e-6
    )


# --------------------------------------------------------------------------------------------
# Swap, consistency and mirror
# --------------------------------------------------------------------------------------------


def test_se2_inverse_matches_geometry():
    d = _deltas(2, b=16)
    np.testing.assert_allclose(se2_inverse(d).numpy(), inverse(d.numpy()), atol=1e-12)
    np.testing.assert_allclose(compose(d.numpy(), se2_inverse(d).numpy()), np.zeros((16, 3)), atol=1e-12)


def test_swap_twice_is_identity_and_turn_left_becomes_turn_right():
    x = _batch()
    target = _deltas(3).float()
    action = torch.tensor([LEFT, RIGHT, FWD, LEFT])
    xs, ts, acts = swap_pairs(x, target, action)
    torch.testing.assert_close(xs[:, :4], x[:, 4:], rtol=0, atol=0)
    torch.testing.assert_close(xs[:, 4:], x[:, :4], rtol=0, atol=0)
    assert acts.tolist() == [RIGHT, LEFT, FWD, RIGHT]
    np.testing.assert_allclose(ts.numpy(), inverse(target.numpy()), atol=1e-6)
    x2, t2, a2 = swap_pairs(xs, ts, acts)
    torch.testing.assert_close(x2, x, rtol=0, atol=0)
    torch.testing.assert_close(t2, target, rtol=0, atol=1e-6)
    assert torch.equal(a2, action)


def test_swapped_left_turn_target_is_the_geometry_inverse():
    # emqa turn_left: 9 degrees, the camera slightly off the rotation axis
    left = np.array([[0.01, -0.002, math.radians(9.0)]])
    _, t, a = swap_pairs(_batch(1), torch.from_numpy(left), torch.tensor([LEFT]))
    np.testing.assert_allclose(t.numpy(), inverse(left), atol=1e-12)
    assert a.item() == RIGHT and t[0, 2] < 0  # a right turn


def test_consistency_losses_zero_for_exact_inverses_and_positive_otherwise():
    fwd = _deltas(4, b=8)
    bwd = se2_inverse(fwd)
    assert float(rotation_consistency_loss(fwd, bwd)) == pytest.approx(0.0, abs=1e-24)
    assert float(position_consistency_loss(fwd, bwd)) == pytest.approx(0.0, abs=1e-24)
    # the residual is the translation of T_bwd * T_fwd (geometry.compose)
    off = bwd + torch.tensor([0.05, -0.02, 0.1], dtype=bwd.dtype)
    residual = compose(off.numpy(), fwd.numpy())
    assert float(rotation_consistency_loss(fwd, off)) == pytest.approx(np.mean(residual[:, 2] ** 2), rel=1e-9)
    assert float(position_consistency_loss(fwd, off)) == pytest.approx(np.mean(residual[:, :2] ** 2), rel=1e-9)
    assert float(position_consistency_loss(fwd, off)) > 0 and float(rotation_consistency_loss(fwd, off)) > 0
    # a backward prediction equal to the forward one is not consistent for a turn
    assert float(position_consistency_loss(fwd, fwd)) > 0


def test_mirror_twice_is_identity_and_left_turn_becomes_right_turn():
    x = _batch()
    target = _deltas(5).float()
    action = torch.tensor([LEFT, RIGHT, FWD, LEFT])
    xm, tm, am = mirror_pairs(x, target, action)
    torch.testing.assert_close(xm[..., 0], x[..., -1], rtol=0, atol=0)
    x2, t2, a2 = mirror_pairs(xm, tm, am)
    torch.testing.assert_close(x2, x, rtol=0, atol=0)
    torch.testing.assert_close(t2, target, rtol=0, atol=0)
    assert torch.equal(a2, action)

    left = torch.tensor([[0.01, -0.002, math.radians(9.0)]])
    _, t, a = mirror_pairs(_batch(1), left, torch.tensor([LEFT]))
    assert a.item() == RIGHT
    torch.testing.assert_close(t, torch.tensor([[-0.01, -0.002, -math.radians(9.0)]]))
