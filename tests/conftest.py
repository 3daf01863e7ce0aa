"""Shared fixtures: the FMU is built once per session; a default seed."""

from __future__ import annotations

import numpy as np
import pytest

DEFAULT_SEED = 1234


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(DEFAULT_SEED)


@pytest.fixture(scope="session")
def fmu_path():
    """Path of the plant FMU for the current sources (built once, cached by source hash)."""
    from nmpc.plant_fmu.build import ensure_fmu

    return ensure_fmu()


@pytest.fixture
def plant(fmu_path):
    """Factory ``plant(**kwargs) -> Plant`` on the session FMU; every plant is closed at teardown."""
    from nmpc.plant_fmu.plant import Plant

    made = []

    def make(**kwargs):
        p = Plant(fmu_path, **kwargs)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
