"""Shared fixtures: the FMU is built once per session; a default seed."""

from __future__ import annotations

import numpy as np
import pytest

DEFAULT_SEED = 1234


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(DEFAULT_SEED)
