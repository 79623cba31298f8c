"""Shared fixtures: the real data in ../shared/data (never copied into the repository)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("POSENOISE_SHARED_DATA", REPO.parent / "shared" / "data"))

settings.register_profile("default", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("default")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The shared data root; its absence is a failure, not a skip."""
    if not (DATA / "trajectories").is_dir():
        pytest.fail(f"shared data not found at {DATA} (set POSENOISE_SHARED_DATA to the shared/data folder)")
    return DATA


@pytest.fixture(scope="session")
def traj_dir(data_dir: Path) -> Path:
    return data_dir / "trajectories"
