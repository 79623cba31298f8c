"""Pose sources: the one knob of every robustness experiment (DESIGN.md, data flow).

A pose source turns a tour into the poses the memory is built with. Spelled on the command line as:

    gt                                  the tour's ground-truth poses
    independent:[ROBOT/]CTRL[:MULT]     EMQA's protocol: every noisy step from the previous GT pose
    perturb:[ROBOT/]CTRL[:MULT]         each GT pose moved by its step's noise
    dead_reckoning:[ROBOT/]CTRL[:MULT]  the actions executed open loop with noise; the estimate
                                        integrates the commands, the frames come from the true path
    vo:DIR                              the VO models of a models directory (``vo train --out DIR``)
                                        integrated along the tour's frames (rendered at GT)

:func:`tour_poses` returns both the estimate and the *truth*: the poses the frames are rendered at
(the tour's GT, except for ``dead_reckoning``, where the agent really drifted). A memory is built
from frames at the truth, placed at the estimate. Adding a kind of noise or an estimator means
adding one entry here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.tours import Tour
from posenoise.errors import PosenoiseError

__all__ = ["PoseSourceError", "POSE_SOURCE_KINDS", "PoseSource", "parse_pose_source", "PoseTrack", "tour_poses"]

POSE_SOURCE_KINDS = ("gt", "independent", "perturb", "dead_reckoning", "vo")


class PoseSourceError(PosenoiseError, ValueError):
    """A pose-source string that does not parse, or a source that cannot run on a tour."""


@dataclass(frozen=True)
class PoseSource:
    """A parsed pose source (module docstring); ``noise`` is the ``[ROBOT/]CTRL[:MULT]`` text."""

    kind: str
    noise: str | None = None
    models_dir: str | None = None

    def __str__(self) -> str:
        if self.kind == "gt":
            return "gt"
        return f"{self.kind}:{self.models_dir if self.kind == 'vo' else self.noise}"


def parse_pose_source(text: str) -> PoseSource:
    """Parse ``gt | independent:ILQR:1.0 | perturb:... | dead_reckoning:... | vo:DIR``."""
    from posenoise.vo.train import VOTrainError, parse_actuation_noise

    s = str(text).strip()
    kind, _, rest = s.partition(":")
    if kind not in POSE_SOURCE_KINDS:
        raise PoseSourceError(f"unknown pose source {s!r}; expected gt, independent:CTRL[:MULT], perturb:CTRL[:MULT], "
                              f"dead_reckoning:CTRL[:MULT] or vo:DIR (CTRL e.g. ILQR, LoCoBot-Lite/Proportional)")
    if kind == "gt":
        if rest:
            raise PoseSourceError(f"pose source {s!r}: 'gt' takes no argument")
        return PoseSource("gt")
    if not rest:
        raise PoseSourceError(f"pose source {s!r}: {kind} needs {'a models directory' if kind == 'vo' else 'a controller'} "
                              f"after ':'")
    if kind == "vo":
        return PoseSource("vo", models_dir=rest)
    try:
        if parse_actuation_noise(rest) is None:
            raise PoseSourceError(f"pose source {s!r}: {kind} needs a noise model, not 'none' (use gt)")
    except VOTrainError as exc:
        raise PoseSourceError(f"pose source {s!r}: {str(exc).removeprefix('--actuation-noise ')}") from None
    return PoseSource(kind, noise=rest)


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """``estimate (T + 1, 3)``: the poses the memory is placed at; ``truth (T + 1, 3)``: where the
    frames are taken (and what the estimate is scored against)."""

    estimate: np.ndarray
    truth: np.ndarray
    source: str


def tour_poses(source: PoseSource | str, tour: Tour, grid: NavGrid, rng: np.random.Generator, *,
               renderer_for=None, vo_set=None) -> PoseTrack:
    """The poses of ``tour`` under ``source``.

    Args:
        source: a :class:`PoseSource` or its string.
        tour: the tour (its actions and GT poses).
        grid: the navigation grid of the tour's scene (noisy steps collide with it).
        rng: the noise draws (seed it per tour).
        renderer_for: ``callable((H, W)) -> Renderer`` of the tour's scene; ``vo`` renders its
            frames at the models' input size with it.
        vo_set: an already loaded :class:`posenoise.vo.predict.VOSet` (else loaded from the source's directory).
    """
    from posenoise.noise.poses import apply_mode
    from posenoise.vo.train import parse_actuation_noise

    src = parse_pose_source(source) if isinstance(source, str) else source
    if src.kind == "gt":
        return PoseTrack(tour.poses.copy(), tour.poses.copy(), str(src))
    if src.kind == "vo":
        from posenoise.datasets.tours import render_tour
        from posenoise.vo.predict import load_vo_set, vo_trajectory

        vo = vo_set if vo_set is not None else load_vo_set(Path(os.fspath(src.models_dir)))
        if vo.spec != tour.spec:
            raise PoseSourceError(f"{src}: the VO models were trained on the {vo.spec!r} action spec; tour "
                                  f"{tour.tour_id} uses {tour.spec!r}")
        if renderer_for is None:
            raise PoseSourceError(f"{src}: the vo pose source needs a renderer of the tour's scene (renderer_for)")
        obs = render_tour(tour, renderer_for(vo.input_hw))
        est = vo_trajectory(vo, obs.rgb, obs.depth, tour.actions, tour.poses[0])
        return PoseTrack(est, tour.poses.copy(), str(src))
    noisy = apply_mode(src.kind, tour, grid, parse_actuation_noise(src.noise), rng)
    return PoseTrack(noisy.estimate, noisy.truth, str(src))
