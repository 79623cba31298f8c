"""Fixtures: the real data the repository ships (``data/``, or another root in ``$POSENOISE_DATA``) and
the noise tables shipped as package data (``posenoise/noise/data/``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("POSENOISE_DATA", REPO / "data"))
NOISE_DATA = REPO / "posenoise" / "noise" / "data"

settings.register_profile("default", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("default")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The real data root (``tum/``, ``trajectories/``); its absence is a failure, not a skip."""
    if not (DATA / "trajectories").is_dir():
        pytest.fail(f"the real data was not found at {DATA} (set POSENOISE_DATA to a folder holding trajectories/ "
                    f"and tum/)")
    return DATA


@pytest.fixture(scope="session")
def noise_data_dir() -> Path:
    """The noise tables shipped with the package (PyRobot actuation, Redwood depth)."""
    return NOISE_DATA


@pytest.fixture(scope="session")
def traj_dir(data_dir: Path) -> Path:
    return data_dir / "trajectories"
