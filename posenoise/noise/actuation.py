"""LoCoBot actuation noise: the PyRobot truncated-Gaussian models of habitat-sim's noisy controls.

Source of the parameters (transcribed once, here): habitat-sim
``habitat_sim/agent/controls/pyrobot_noisy_controls.py`` (MIT licence), the models fitted by
PyRobot (Murali et al., 2019) for LoCoBot and LoCoBot-Lite under the ILQR, Proportional and
Movebase controllers. Each model is ``[mean list, variance list]`` of a Gaussian with a diagonal
covariance: the second list holds VARIANCES (stdev = sqrt). ``linear`` is
``[along the heading, perpendicular (to the right)]`` in metres, ``rotation`` is ``[yaw]`` in
radians; ``linear_motion`` applies to move_forward, ``rotational_motion`` to the turns.

Sampling, as habitat-sim does it (habitat-sim's PyRobot noisy controls):
    - every dimension is drawn from a normal truncated to mean +- 3 stdev;
    - move_forward: the along-heading component is also bounded below at ``-0.95 |step|``; turns:
      the rotation component is bounded below at ``-0.95 |turn angle|``; these bounds are in the
      model's own units, before the multiplier;
    - ``noise = multiplier * sample`` (mean and stdev scale together);
    - the linear noise is multiplied by ``sign(translation + 1e-8)`` (+1 for every action: turns
      translate by 0) and the rotation noise by ``sign(rotation + 1e-8)`` (+1 for forward and left,
      -1 for right), so right turns overshoot like left turns;
    - the motion: translate along the heading by ``amount + n_along`` and to the right by
      ``n_perp``, then rotate by ``angle + n_rot`` (:func:`posenoise.datasets.agent.step_pose`).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from scipy.stats import truncnorm

from posenoise.datasets.agent import Action, ActionSpec, get_spec
from posenoise.errors import PosenoiseError

__all__ = [
    "ActuationNoiseError",
    "PYROBOT_NOISE_MODELS",
    "ROBOTS",
    "CONTROLLERS",
    "TruncatedGaussian",
    "MotionModel",
    "LoCoBotNoise",
    "truncated_moments",
]


class ActuationNoiseError(PosenoiseError, ValueError):
    """An unknown robot or controller, or an impossible multiplier."""


# (mean, variance) per model; transcribed from habitat-sim (see the module docstring).
_RAW = {
    "LoCoBot": {
        "ILQR": {"linear_motion": {"linear": ((0.014, 0.009), (0.006, 0.005)), "rotation": ((0.008,), (0.004,))},
                 "rotational_motion": {"linear": ((0.003, 0.003), (0.002, 0.003)), "rotation": ((0.023,), (0.012,))}},
        "Proportional": {"linear_motion": {"linear": ((0.017, 0.042), (0.007, 0.023)), "rotation": ((0.031,), (0.026,))},
                         "rotational_motion": {"linear": ((0.001, 0.005), (0.001, 0.004)), "rotation": ((0.043,), (0.017,))}},
        "Movebase": {"linear_motion": {"linear": ((0.074, 0.036), (0.019, 0.033)), "rotation": ((0.189,), (0.038,))},
                     "rotational_motion": {"linear": ((0.002, 0.003), (0.0, 0.002)), "rotation": ((0.219,), (0.019,))}},
    },
    "LoCoBot-Lite": {
        "ILQR": {"linear_motion": {"linear": ((0.142, 0.023), (0.008, 0.008)), "rotation": ((0.031,), (0.028,))},
                 "rotational_motion": {"linear": ((0.002, 0.002), (0.001, 0.002)), "rotation": ((0.122,), (0.03,))}},
        "Proportional": {"linear_motion": {"linear": ((0.135, 0.043), (0.007, 0.009)), "rotation": ((0.049,), (0.009,))},
                         "rotational_motion": {"linear": ((0.002, 0.002), (0.002, 0.001)), "rotation": ((0.054,), (0.061,))}},
        "Movebase": {"linear_motion": {"linear": ((0.192, 0.117), (0.055, 0.144)), "rotation": ((0.128,), (0.143,))},
                     "rotational_motion": {"linear": ((0.002, 0.001), (0.001, 0.001)), "rotation": ((0.173,), (0.025,))}},
    },
}
PYROBOT_NOISE_MODELS = MappingProxyType(_RAW)
ROBOTS = tuple(_RAW)
CONTROLLERS = ("ILQR", "Proportional", "Movebase")
TRUNCATION_SIGMA = 3.0
LOWER_BOUND_FRACTION = 0.95


def truncated_moments(mean: np.ndarray, std: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of ``N(mean, std^2)`` truncated to ``[mean + lo std, mean + hi std]``.

    ``lo``/``hi`` are in standard units. With ``alpha = lo``, ``beta = hi``, ``Z = Phi(beta) -
    Phi(alpha)``: ``E = mean + std (phi(alpha) - phi(beta)) / Z`` and ``Var = std^2 [1 + (alpha
    phi(alpha) - beta phi(beta)) / Z - ((phi(alpha) - phi(beta)) / Z)^2]`` (scipy's ``truncnorm``).
    A zero stdev gives the mean and zero variance.
    """
    mean, std = np.asarray(mean, float), np.asarray(std, float)
    m, v = truncnorm.stats(np.asarray(lo, float), np.asarray(hi, float), moments="mv")
    return mean + std * m, std * std * v


@dataclass(frozen=True)
class TruncatedGaussian:
    """A diagonal Gaussian of ``mean`` and ``variance`` truncated at +-3 stdev per dimension."""

    mean: tuple[float, ...]
    variance: tuple[float, ...]

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.asarray(self.variance, float))

    def bounds(self, lower: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Standard-unit truncation ``(lo, hi)`` per dimension, with optional extra lower bounds
        (``(n, d)`` absolute values in the model's units, nan = none), as habitat combines them."""
        d = len(self.mean)
        lo = np.full(d, -TRUNCATION_SIGMA)
        hi = np.full(d, TRUNCATION_SIGMA)
        if lower is None:
            return lo, hi
        lower = np.asarray(lower, float)
        std = self.std
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (lower - np.asarray(self.mean)) / np.where(std > 0, std, np.inf)
        return np.maximum(lo, np.where(np.isnan(lower), -np.inf, z)), np.broadcast_to(hi, lower.shape)

    def sample(self, rng: np.random.Generator, n: int, *, lower: np.ndarray | None = None) -> np.ndarray:
        """``(n, d)`` samples; ``lower`` as in :meth:`bounds` (``(n, d)``)."""
        return sample_truncated(rng, n, [(self, lower)])[0]

    def _draw_parts(self, n: int, lower: np.ndarray | None):
        """``(lo, hi, loc, scale)`` rows ``(k, n)`` of the dimensions with noise, and the ``(n, d)`` output
        holding the mean in the dimensions without (they draw nothing)."""
        lo, hi = self.bounds(lower)
        d = len(self.mean)
        lo, hi = np.broadcast_to(lo, (n, d)), np.broadcast_to(hi, (n, d))
        std, mean = self.std, np.asarray(self.mean, float)
        out = np.empty((n, d))
        live = np.flatnonzero(std != 0)
        out[:, std == 0] = mean[std == 0]
        return out, live, (lo[:, live].T, hi[:, live].T, np.repeat(mean[live, None], n, 1),
                           np.repeat(std[live, None], n, 1))

    def moments(self, *, lower: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance per dimension under the truncation (``(d,)`` or ``(n, d)``)."""
        lo, hi = self.bounds(lower)
        return truncated_moments(np.asarray(self.mean), self.std, lo, hi)


def sample_truncated(rng: np.random.Generator, n: int,
                     parts: list[tuple[TruncatedGaussian, np.ndarray | None]]) -> list[np.ndarray]:
    """``n`` samples of each ``(gaussian, lower)`` in ``parts`` (``(n, d)`` each; ``lower`` as in
    :meth:`TruncatedGaussian.bounds`), in one draw: dimension by dimension, part by part, ``n`` uniforms
    each, mapped through scipy's ``truncnorm`` inverse CDF (a dimension without noise draws nothing),
    which is the order and arithmetic of one ``truncnorm.rvs(size=n)`` call per dimension (the same
    values from the same generator state) at a fraction of its per-call cost."""
    outs, rows, slots = [], [], []
    for g, lower in parts:
        out, live, cols = g._draw_parts(n, lower)
        outs.append(out)
        rows.append(cols)
        slots += [(len(outs) - 1, k) for k in live]
    if slots:
        lo, hi, loc, scale = (np.concatenate([r[i] for r in rows]) for i in range(4))
        vals = truncnorm.rvs(lo, hi, loc=loc, scale=scale, size=lo.shape, random_state=rng)
        for row, (j, k) in zip(vals, slots):
            outs[j][:, k] = row
    return outs


@dataclass(frozen=True)
class MotionModel:
    """The ``linear`` (along, perp) and ``rotation`` noise of one motion type."""

    linear: TruncatedGaussian
    rotation: TruncatedGaussian


class LoCoBotNoise:
    """Actuation noise of one (robot, controller, multiplier): the sampler of
    :class:`posenoise.datasets.agent.ActuationNoise` plus its closed-form moments.

    Args:
        robot: ``"LoCoBot"`` or ``"LoCoBot-Lite"``.
        controller: ``"ILQR"``, ``"Proportional"`` or ``"Movebase"``.
        multiplier: scales mean and stdev together; >= 0 (0 = noiseless).
    """

    def __init__(self, robot: str = "LoCoBot", controller: str = "ILQR", multiplier: float = 1.0) -> None:
        if robot not in _RAW:
            raise ActuationNoiseError(f"unknown robot {robot!r}; expected one of {', '.join(ROBOTS)}")
        if controller not in _RAW[robot]:
            raise ActuationNoiseError(f"unknown controller {controller!r}; expected one of {', '.join(CONTROLLERS)}")
        try:
            multiplier = float(multiplier)
        except (TypeError, ValueError):
            raise ActuationNoiseError(f"the noise multiplier must be a number. Got {multiplier!r}") from None
        if not (multiplier >= 0 and np.isfinite(multiplier)):
            raise ActuationNoiseError(f"the noise multiplier must be >= 0. Got {multiplier}")
        self.robot, self.controller, self.multiplier = robot, controller, multiplier
        raw = _RAW[robot][controller]
        self.models = {kind: MotionModel(TruncatedGaussian(*raw[kind]["linear"]), TruncatedGaussian(*raw[kind]["rotation"]))
                       for kind in ("linear_motion", "rotational_motion")}

    @classmethod
    def parse(cls, text: str) -> "LoCoBotNoise":
        """The noise spec ``"[ROBOT/]CTRL[:MULT]"``: ``"ILQR"``, ``"ILQR:0.5"``,
        ``"LoCoBot-Lite/Proportional:2"``. The robot defaults to LoCoBot, the multiplier to 1.

        Raises:
            ActuationNoiseError: an unknown robot or controller, or a multiplier that is not a number >= 0.
        """
        s = str(text).strip()
        robot, _, rest = s.rpartition("/")
        controller, _, mult = rest.partition(":")
        if not controller:
            raise ActuationNoiseError(f"noise {s!r}: expected [ROBOT/]CONTROLLER[:MULTIPLIER], e.g. ILQR:1.0 or "
                                      f"LoCoBot-Lite/Proportional:0.5")
        try:
            multiplier = float(mult) if mult else 1.0
        except ValueError:
            raise ActuationNoiseError(f"noise {s!r}: the multiplier after ':' must be a number") from None
        try:
            return cls(robot or "LoCoBot", controller, multiplier)
        except ActuationNoiseError as exc:
            raise ActuationNoiseError(f"noise {s!r}: {exc}") from None

    def scaled(self, factor: float) -> "LoCoBotNoise":
        """The same robot and controller at ``factor`` times this multiplier."""
        return LoCoBotNoise(self.robot, self.controller, self.multiplier * float(factor))

    def __str__(self) -> str:
        """The spec :meth:`parse` reads back: ``"LoCoBot/ILQR:0.5"``."""
        return f"{self.robot}/{self.controller}:{self.multiplier:g}"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LoCoBotNoise):
            return NotImplemented
        return (self.robot, self.controller, self.multiplier) == (other.robot, other.controller, other.multiplier)

    def __hash__(self) -> int:
        return hash((self.robot, self.controller, self.multiplier))

    def __repr__(self) -> str:
        return f"LoCoBotNoise({self.robot!r}, {self.controller!r}, multiplier={self.multiplier})"

    def _parts(self, action: int, spec: ActionSpec):
        """(model, lower bounds of linear (2,), lower bound of rotation (1,), rotation sign)."""
        a = Action(int(action))
        if a is Action.MOVE_FORWARD:
            return (self.models["linear_motion"], np.array([-LOWER_BOUND_FRACTION * spec.forward_m, np.nan]),
                    None, 1.0)
        if a in (Action.TURN_LEFT, Action.TURN_RIGHT):
            return (self.models["rotational_motion"], None, np.array([-LOWER_BOUND_FRACTION * spec.turn_rad]),
                    1.0 if a is Action.TURN_LEFT else -1.0)
        return None

    def sample_many(self, actions: np.ndarray, spec: ActionSpec | str, rng: np.random.Generator) -> np.ndarray:
        """``(T, 3)`` noise ``(d_along_m, d_perp_m, d_rot_rad)`` for a sequence of actions (STOP: 0).

        Vectorised per action kind; the draws follow the order of the kinds (forward, left,
        right), so a given rng state gives the same noise for the same actions.
        """
        spec = get_spec(spec)
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        out = np.zeros((actions.size, 3))
        for a in (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT):
            idx = np.flatnonzero(actions == a)
            if idx.size == 0:
                continue
            model, lin_lower, rot_lower, rot_sign = self._parts(a, spec)
            lin, rot = sample_truncated(rng, idx.size, [
                (model.linear, None if lin_lower is None else np.tile(lin_lower, (idx.size, 1))),
                (model.rotation, None if rot_lower is None else np.tile(rot_lower, (idx.size, 1)))])
            out[idx, 0] = self.multiplier * lin[:, 0]
            out[idx, 1] = self.multiplier * lin[:, 1]
            out[idx, 2] = self.multiplier * rot_sign * rot[:, 0]
        return out

    def sample(self, action: int, spec: ActionSpec, rng: np.random.Generator) -> np.ndarray:
        """One action's noise ``(d_along_m, d_perp_m, d_rot_rad)``: the agent's ``ActuationNoise`` hook."""
        return self.sample_many(np.array([int(action)]), spec, rng)[0]

    def moments(self, action: int, spec: ActionSpec | str) -> tuple[np.ndarray, np.ndarray]:
        """Closed-form mean and variance of ``(d_along, d_perp, d_rot)`` for one action."""
        spec = get_spec(spec)
        parts = self._parts(int(action), spec)
        if parts is None:
            return np.zeros(3), np.zeros(3)
        model, lin_lower, rot_lower, rot_sign = parts
        m_lin, v_lin = model.linear.moments(lower=lin_lower)
        m_rot, v_rot = model.rotation.moments(lower=rot_lower)
        k = self.multiplier
        mean = np.array([k * m_lin[0], k * m_lin[1], k * rot_sign * m_rot[0]])
        var = np.array([k * k * v_lin[0], k * k * v_lin[1], k * k * v_rot[0]])
        return mean, var

    def bounds(self, action: int, spec: ActionSpec | str) -> tuple[np.ndarray, np.ndarray]:
        """Closed interval ``(lo, hi)`` that every sample of ``(d_along, d_perp, d_rot)`` lies in."""
        spec = get_spec(spec)
        parts = self._parts(int(action), spec)
        if parts is None:
            return np.zeros(3), np.zeros(3)
        model, lin_lower, rot_lower, rot_sign = parts
        lo_l, hi_l = model.linear.bounds(lin_lower)
        lo_r, hi_r = model.rotation.bounds(rot_lower)
        mean_l, std_l = np.asarray(model.linear.mean), model.linear.std
        mean_r, std_r = np.asarray(model.rotation.mean), model.rotation.std
        k = self.multiplier
        lin_lo, lin_hi = k * (mean_l + lo_l * std_l), k * (mean_l + hi_l * std_l)
        rot_lo, rot_hi = k * (mean_r + lo_r * std_r), k * (mean_r + hi_r * std_r)
        if rot_sign < 0:
            rot_lo, rot_hi = -rot_hi, -rot_lo
        return np.array([lin_lo[0], lin_lo[1], rot_lo[0]]), np.array([lin_hi[0], lin_hi[1], rot_hi[0]])
