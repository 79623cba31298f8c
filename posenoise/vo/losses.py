"""Losses and pair augmentations of the VO recipe (PointNav-VO, Zhao et al. ICCV 2021).

Deltas are ``(B, 3)`` tensors ``(dx, dz, dyaw)``: the pose of frame t+1 in frame t (metres, metres,
radians), Habitat frame (x right, the agent looks along -z, ``dyaw > 0`` turns left), composed as
:mod:`posenoise.geometry` does: ``R(yaw) = [[cos, sin], [-sin, cos]]`` on ``(x, z)``.

Inputs ``x`` are ``(B, 8, H, W)`` = ``[rgb_t (3), depth_t (1), rgb_t+1 (3), depth_t+1 (1)]``
(:func:`posenoise.vo.model.make_input`). Actions are ``(B,)`` integer tensors of Habitat's ids
(:class:`posenoise.datasets.agent.Action`: 1 move_forward, 2 turn_left, 3 turn_right).

- :func:`regression_loss`: sum over the three axes of the per-axis batch MSE (weights 1).
- :func:`gaussian_nll_loss`: the same sum for a Gaussian head with per-axis log-variances.
- :func:`swap_pairs`: the observation-order swap (PointNav-VO's geometric invariance): frames
  exchanged, target replaced by its SE(2) inverse, turn_left <-> turn_right.
- :func:`rotation_consistency_loss`, :func:`position_consistency_loss`: PointNav-VO's joint
  losses between the predictions for both orders of the same pairs.
- :func:`mirror_pairs`: the left/right flip (Partsey et al., CVPR 2022).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from posenoise.datasets.agent import Action
from posenoise.vo.model import IN_CHANNELS, VOError

__all__ = [
    "per_axis_mse",
    "regression_loss",
    "gaussian_nll_loss",
    "se2_inverse",
    "swap_frames",
    "swap_targets",
    "swap_actions",
    "swap_pairs",
    "rotation_consistency_loss",
    "position_consistency_loss",
    "mirror_frames",
    "mirror_targets",
    "mirror_pairs",
]

_FRAME_CHANNELS = IN_CHANNELS // 2  # rgb (3) + depth (1) per frame


def _check_delta(t: Tensor, name: str) -> None:
    if t.ndim != 2 or t.shape[1] != 3:
        raise VOError(f"{name} must have shape (B, 3) as (dx, dz, dyaw). Got shape {tuple(t.shape)}")


def _check_same(a: Tensor, b: Tensor, names: str) -> None:
    if a.shape != b.shape:
        raise VOError(f"{names} must have the same shape. Got {tuple(a.shape)} and {tuple(b.shape)}")


def _check_x(x: Tensor) -> None:
    if x.ndim != 4 or x.shape[1] != IN_CHANNELS:
        raise VOError(f"x must have shape (B, {IN_CHANNELS}, H, W). Got shape {tuple(x.shape)}")


# --------------------------------------------------------------------------------------------
# Regression losses
# --------------------------------------------------------------------------------------------


def per_axis_mse(pred: Tensor, target: Tensor) -> Tensor:
    """Batch mean squared error of each axis: ``(B, 3), (B, 3) -> (3,)`` (m^2, m^2, rad^2)."""
    _check_delta(pred, "pred")
    _check_same(pred, target, "pred and target")
    return ((pred - target) ** 2).mean(dim=0)


def regression_loss(pred: Tensor, target: Tensor) -> Tensor:
    """PointNav-VO's loss: ``sum_k mean_b (pred[b, k] - target[b, k])^2``, weights 1; a scalar.

    Metres and radians are added as they are (PointNav-VO weighs every term 1).
    """
    return per_axis_mse(pred, target).sum()


def gaussian_nll_loss(pred: Tensor, logvar: Tensor, target: Tensor, *, eps: float = 1e-6) -> Tensor:
    """Gaussian negative log-likelihood of a per-axis heteroscedastic head; a scalar.

    ``sum_k mean_b 0.5 * (log v[b, k] + (pred[b, k] - target[b, k])^2 / v[b, k])`` with
    ``v = max(exp(logvar), eps)``: ``torch.nn.functional.gaussian_nll_loss(pred, target, v,
    reduction="mean")`` (no constant term, same clamp) times 3, i.e. summed over the axes like
    :func:`regression_loss` instead of averaged. With ``logvar = 0`` it is half the regression loss.

    Args:
        pred, target: ``(B, 3)`` deltas.
        logvar: ``(B, 3)`` predicted log-variances (log m^2, log m^2, log rad^2).
        eps: lower clamp of the variance, as torch's.
    """
    _check_delta(pred, "pred")
    _check_same(pred, target, "pred and target")
    _check_same(pred, logvar, "pred and logvar")
    logvar = logvar.clamp(min=math.log(eps))
    nll = 0.5 * (logvar + (pred - target) ** 2 * torch.exp(-logvar))
    return nll.mean(dim=0).sum()


# --------------------------------------------------------------------------------------------
# Observation-order swap
# --------------------------------------------------------------------------------------------


def _wrap(angle: Tensor) -> Tensor:
    """Wrap to ``[-pi, pi)``; values already inside are returned exactly (no rounding)."""
    wrapped = torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi
    inside = (angle >= -math.pi) & (angle < math.pi)
    return torch.where(inside, angle, wrapped)


def se2_inverse(delta: Tensor) -> Tensor:
    """SE(2) inverse of ``(B, 3)`` deltas, as :func:`posenoise.geometry.inverse` in torch.

    ``(p, yaw)^-1 = (-R(-yaw) p, -yaw)`` with ``R(-yaw) = [[cos, -sin], [sin, cos]]``:
    ``x' = -(cos x - sin z)``, ``z' = -(sin x + cos z)``, ``yaw' = wrap(-yaw)`` in ``[-pi, pi)``.
    Differentiable; same dtype and device.
    """
    _check_delta(delta, "delta")
    x, z, yaw = delta.unbind(dim=1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([-(c * x - s * z), -(s * x + c * z), _wrap(-yaw)], dim=1)


def swap_frames(x: Tensor) -> Tensor:
    """Exchange the two frames of ``(B, 8, H, W)`` inputs: channels 0-3 <-> 4-7 (a new tensor)."""
    _check_x(x)
    return torch.cat([x[:, _FRAME_CHANNELS:], x[:, :_FRAME_CHANNELS]], dim=1)


def swap_targets(target: Tensor) -> Tensor:
    """Target of a swapped pair: the inverse motion, ``(B, 3) -> (B, 3)`` (:func:`se2_inverse`)."""
    return se2_inverse(target)


def _swap_left_right(action: Tensor) -> Tensor:
    if action.ndim != 1 or action.is_floating_point():
        raise VOError(f"action must be a (B,) integer tensor of Habitat action ids. Got {action.dtype} {tuple(action.shape)}")
    left, right = int(Action.TURN_LEFT), int(Action.TURN_RIGHT)
    out = action.clone()
    out[action == left] = right
    out[action == right] = left
    return out


def swap_actions(action: Tensor) -> Tensor:
    """Action ids of swapped pairs: turn_left (2) <-> turn_right (3); other ids unchanged.

    A swapped move_forward pair is a backward step, which has no Habitat action: its id stays 1
    and its target (the inverse) is still exact, so train forward models on unswapped pairs only
    (PointNav-VO swaps the turns only).
    """
    return _swap_left_right(action)


def _check_batch(x: Tensor, target: Tensor, action: Tensor) -> None:
    """Shapes of a batch ``(x (B, 8, H, W), target (B, 3), action (B,))``."""
    _check_x(x)
    _check_delta(target, "target")
    if action.shape != (x.shape[0],) or target.shape[0] != x.shape[0]:
        raise VOError(
            f"x, target and action must share the batch size. Got {tuple(x.shape)}, {tuple(target.shape)}, {tuple(action.shape)}"
        )


def swap_pairs(x: Tensor, target: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Swap the observation order of a batch: frames, targets and actions.

    A turn_left pair ``(o_t, o_t+1, delta)`` becomes the turn_right pair ``(o_t+1, o_t, delta^-1)``.
    Swapping twice returns the input (targets up to float rounding of the inverse).

    Args:
        x: ``(B, 8, H, W)`` inputs.
        target: ``(B, 3)`` deltas ``(dx m, dz m, dyaw rad)``.
        action: ``(B,)`` integer Habitat action ids.

    Returns:
        ``(swap_frames(x), swap_targets(target), swap_actions(action))``.
    """
    _check_batch(x, target, action)
    return swap_frames(x), swap_targets(target), swap_actions(action)


# --------------------------------------------------------------------------------------------
# Consistency between the two orders (PointNav-VO's joint left/right stage)
# --------------------------------------------------------------------------------------------


def rotation_consistency_loss(pred_fwd: Tensor, pred_bwd: Tensor) -> Tensor:
    """``L_rot = mean_b (yaw_fwd + yaw_bwd)^2``; a scalar, rad^2.

    ``pred_fwd (B, 3)`` is the prediction for ``(o_t, o_t+1)``, ``pred_bwd (B, 3)`` for the swapped
    ``(o_t+1, o_t)`` of the same pairs. The sum is not wrapped (VO turns are far from +-pi).
    """
    _check_delta(pred_fwd, "pred_fwd")
    _check_same(pred_fwd, pred_bwd, "pred_fwd and pred_bwd")
    return ((pred_fwd[:, 2] + pred_bwd[:, 2]) ** 2).mean()


def position_consistency_loss(pred_fwd: Tensor, pred_bwd: Tensor) -> Tensor:
    """``L_pos = mean over the batch and the 2 axes of (p_bwd + R(yaw_bwd) p_fwd)^2``; a scalar, m^2.

    ``p_bwd + R(yaw_bwd) p_fwd`` is the translation of ``T_bwd * T_fwd`` (compose as in
    :func:`posenoise.geometry.compose`), which is the identity when the backward prediction is
    the exact inverse: with ``T_bwd = (-R(-yaw) p, -yaw)`` it is ``-R(-yaw) p + R(-yaw) p = 0``.
    So the geometric-invariance formula (Zhao et al.), with ``R(psi) = [[cos, sin], [-sin, cos]]`` on ``(x, z)``, is exactly
    zero for exact inverses under our convention and is used as written.
    """
    _check_delta(pred_fwd, "pred_fwd")
    _check_same(pred_fwd, pred_bwd, "pred_fwd and pred_bwd")
    x_f, z_f = pred_fwd[:, 0], pred_fwd[:, 1]
    c, s = torch.cos(pred_bwd[:, 2]), torch.sin(pred_bwd[:, 2])
    res_x = pred_bwd[:, 0] + c * x_f + s * z_f
    res_z = pred_bwd[:, 1] - s * x_f + c * z_f
    return torch.stack([res_x, res_z], dim=1).pow(2).mean()


# --------------------------------------------------------------------------------------------
# Left/right mirror (Partsey et al., CVPR 2022)
# --------------------------------------------------------------------------------------------


def mirror_frames(x: Tensor) -> Tensor:
    """Flip both frames of ``(B, 8, H, W)`` inputs horizontally (along W): a new tensor."""
    _check_x(x)
    return torch.flip(x, dims=(3,))


def mirror_targets(target: Tensor) -> Tensor:
    """Target of a mirrored pair: ``(dx, dz, dyaw) -> (-dx, dz, -dyaw)``, ``(B, 3)``.

    Mirroring the images reflects the world in the plane x = 0 of the camera, ``diag(-1, 1)``
    on ``(x, z)``; conjugating an SE(2) motion by that reflection negates dx and the yaw.
    """
    _check_delta(target, "target")
    return target * target.new_tensor([-1.0, 1.0, -1.0])


def mirror_pairs(x: Tensor, target: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Left/right flip of a batch: both frames mirrored, ``dx`` and ``dyaw`` negated, turns swapped.

    A turn_left pair becomes a turn_right pair (move_forward stays move_forward). Mirroring
    twice is the identity (exactly).

    Args:
        x: ``(B, 8, H, W)`` inputs.
        target: ``(B, 3)`` deltas ``(dx m, dz m, dyaw rad)``.
        action: ``(B,)`` integer Habitat action ids.

    Returns:
        ``(mirror_frames(x), mirror_targets(target), turn_left <-> turn_right of action)``.
    """
    _check_batch(x, target, action)
    return mirror_frames(x), mirror_targets(target), _swap_left_right(action)
