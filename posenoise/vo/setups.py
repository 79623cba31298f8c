"""Named data set-ups of VO training: which camera, actions, noise and houses a model learns from.

``emqa`` (the default): the set-up of our EMQA tours; every field its default in
:class:`posenoise.vo.train.TrainSettings` (camera 1.25 m high, 90 deg HFOV, square frames, agent
radius 0.10 m, the emqa 0.10 m / 9 deg actions). Pass actuation and sensor noise on their own.

``challenge2020``: the set-up PointNav-VO's released models were trained in (Zhao et al., ICCV 2021,
Sec. 4 and its released configs; the Habitat PointNav Challenge 2020 task, habitat-lab
``challenge_pointnav2020.local.rgbd.yaml``), which EMQA applied zero-shot as its "pre-trained" row:

    actions     pointnav spec: 0.25 m forward, 30 deg turns
    camera      0.88 m above the floor, 70 deg horizontal field of view, 341 x 192 (W x H) frames;
                here the profile's ``vo.image_height`` rows and ``round(H * 341 / 192)`` columns
    agent       radius 0.18 m, no sliding along walls (ours never slides)
    actuation   LoCoBot Proportional controller at multiplier 0.5
    sensors     Gaussian RGB noise, intensity 0.1; Redwood depth noise
    houses      their own: drawn from the ``vo_houses_challenge2020`` seed stream (never the houses of
                the emqa set-up's training or of ``scenes make``), rendered with another texture seed
                (our generator's one style knob: other procedural textures on the same materials),
                standing in for Gibson scenes against the evaluation's houses

A model of another camera is evaluated on our frames as a user of the released models would use it:
frames rendered with the evaluation's camera and resized to the model's input (see
:func:`posenoise.vo.predict.resample_frames`).
"""

from __future__ import annotations

from typing import Any

from posenoise.errors import PosenoiseError

__all__ = ["SETUPS", "CHALLENGE_2020_WH", "setup_overrides", "setup_settings"]

CHALLENGE_2020_WH = (341, 192)  # PointNav-VO's RGB-D frames, width x height
SETUPS = ("emqa", "challenge2020")


def setup_overrides(name: str, *, image_height: int) -> dict[str, Any]:
    """The :class:`~posenoise.vo.train.TrainSettings` fields set-up ``name`` sets (``emqa``: none).

    Raises:
        PosenoiseError: an unknown set-up (the message lists them).
    """
    if name == "emqa":
        return {}
    if name == "challenge2020":
        w, h = CHALLENGE_2020_WH
        return {"spec": "pointnav", "hfov_deg": 70.0, "camera_height_m": 0.88, "agent_radius_m": 0.18,
                "image_hw": (int(image_height), int(round(image_height * w / h))),
                "actuation_noise": "LoCoBot/Proportional:0.5", "sensor_noise": "gaussian:0.1,redwood:1",
                "house_stream": "vo_houses_challenge2020", "texture_seed": 1}
    raise PosenoiseError(f"unknown VO set-up {name!r}; expected one of {', '.join(SETUPS)}")


def setup_settings(name: str, *, image_height: int, spec: str | None = None, actuation_noise: str | None = None,
                   sensor_noise: str | None = None) -> dict[str, Any]:
    """Keyword arguments of :func:`posenoise.vo.train.settings_from_config` for set-up ``name``: its fields,
    with ``spec`` and the two noise specs given here winning over the set-up's (None: the set-up's; the
    emqa spec and no noise when it sets none)."""
    kw = setup_overrides(name, image_height=image_height)
    kw["spec"] = spec if spec is not None else kw.get("spec", "emqa")
    if actuation_noise is not None:
        kw["actuation_noise"] = actuation_noise
    if sensor_noise is not None:
        kw["sensor_noise"] = sensor_noise
    kw.setdefault("actuation_noise", None)
    return kw
