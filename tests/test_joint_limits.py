"""Joint-position bounds on the NMPC's predictions (paper eq. 9's state bounds)."""

from __future__ import annotations

import numpy as np
import pytest
from test_cost import _setup

from nmpc.workflows.schema import ControllerConfig, WorkflowError, parse_workflow

LIMITS = {"q_min_deg": (-60.0, -20.0, -160.0, -140.0), "q_max_deg": (60.0, 130.0, 10.0, 70.0)}


def test_rows_are_the_bounds_and_their_jacobian_is_exact(rng: np.random.Generator) -> None:
    _, cost, f, _ = _setup(5, 2, rng, **LIMITS)
    _, plain, _, _ = _setup(5, 2, np.random.default_rng(0))
    assert cost.n_constraints(5) == plain.n_constraints(5) + 40
    u = rng.uniform(-6, 6, 8)
    ev, q, _ = f(u, jac=True)
    lo, hi = np.radians(LIMITS["q_min_deg"]), np.radians(LIMITS["q_max_deg"])
    rows = ev.g[-40:]
    assert np.allclose(rows[:20], (hi - q).ravel()) and np.allclose(rows[20:], (q - lo).ravel())
    h = 1e-6
    fd = np.zeros((40, u.size))
    for i in range(u.size):
        e = np.zeros_like(u)
        e[i] = h
        fd[:, i] = (f(u + e)[0].g[-40:] - f(u - e)[0].g[-40:]) / (2 * h)
    np.testing.assert_allclose(ev.jac_g[-40:], fd, atol=1e-7)


def test_bounds_must_come_in_pairs_and_be_ordered() -> None:
    with pytest.raises(ValueError, match="together"):
        ControllerConfig(q_min_deg=(0, 0, 0, 0))
    with pytest.raises(ValueError, match="below"):
        ControllerConfig(q_min_deg=(0, 0, 0, 0), q_max_deg=(1, 1, -1, 1))
    with pytest.raises(WorkflowError, match="controller"):
        parse_workflow({"controller": {"q_min_deg": [10, 0, 0, 0], "q_max_deg": [0, 1, 1, 1]}})
