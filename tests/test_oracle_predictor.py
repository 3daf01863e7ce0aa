"""The oracle predictor's Jacobians w.r.t. the NMPC's held decision vector."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.controller.nmpc import NMPC
from nmpc.controller.predictors import OraclePredictor


def _held(u: np.ndarray, Np: int, Nc: int) -> np.ndarray:
    return u.reshape(Nc, 4)[np.minimum(np.arange(Np), Nc - 1)]


@pytest.mark.parametrize("Np,Nc", [(6, 2), (5, 1), (4, 4)])
def test_held_jacobian_equals_the_full_one_mapped_to_u(fmu_path, rng, Np: int, Nc: int) -> None:
    """dq/du from one perturbation per block equals the per-step finite differences summed
    over the held steps (the NMPC's map), to the differences' own accuracy, with fewer
    plant steps."""
    oracle = OraclePredictor(fmu_path, Ts=0.1, params={"payload_mass": 5.0}, V_max=24.0)
    try:
        q0 = np.radians([20.0, 60.0, -70.0, -30.0])
        dq0 = np.radians([10.0, -20.0, 5.0, 30.0])
        u = rng.uniform(-10, 10, 4 * Nc)
        u[-1] = 24.0  # at the bound: that block is perturbed inwards
        V = _held(u, Np, Nc)
        n0 = oracle.rollouts
        Q, D, dQ, dD = oracle.rollout_jac(q0, dq0, V)
        full_steps = oracle.rollouts - n0
        n0 = oracle.rollouts
        Qh, Dh, dQu, dDu = oracle.rollout_jac_held(q0, dq0, V, Nc)
        held_steps = oracle.rollouts - n0
        np.testing.assert_array_equal(Qh, Q)
        np.testing.assert_array_equal(Dh, D)
        ctrl_map = NMPC._map_jac.__get__(type("C", (), {"Nc": Nc})())
        for a, b in [(dQu, ctrl_map(dQ)), (dDu, ctrl_map(dD))]:
            scale = np.abs(b).max()
            assert scale > 1e-3
            np.testing.assert_allclose(a, b, rtol=0, atol=2e-4 * scale)
        assert held_steps == Np + sum(4 * (Np - b) for b in range(Nc))
        assert full_steps == Np + sum(4 * (Np - b) for b in range(Np))
        if Nc < Np:  # inputs that are not held are refused
            V2 = V.copy()
            V2[-1, 0] += 1.0
            with pytest.raises(NmpcError, match="hold"):
                oracle.rollout_jac_held(q0, dq0, V2, Nc)
    finally:
        oracle.close()
