"""The NMPC block on an exactly known model (linear toy as plant and predictor)."""

from __future__ import annotations

import numpy as np

from nmpc.controller.geometry import Spheres, end_effector, inverse_kinematics
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.controller.predictors import LinearToyPredictor
from nmpc.workflows.schema import ControllerConfig

NO_OBS = Spheres(np.zeros((0, 3)), np.zeros(0))


def test_tracks_a_straight_segment_at_Ts_0_1_exact_model() -> None:
    Ts = 0.1
    cfg = ControllerConfig(Np=10, Nc=2, Q=1.0, R=0.02)
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=7.5)
    toy = LinearToyPredictor(Ts)
    ctrl = NMPC(cfg, path, NO_OBS, toy, Ts)
    q, dq = inverse_kinematics([0.5, -0.3, 0.5], np.radians([-30, 60, -60, -60])), np.zeros(4)
    errs = []
    for k in range(45):
        res = ctrl.step(k * Ts, q, dq)
        assert not res.fallback and np.all(np.abs(res.V) <= 24.0)
        q, dq = toy.step(q, dq, res.V)
        assert np.allclose(res.predicted_q, q)  # exact model: the one-step prediction is the plant
        errs.append(np.linalg.norm(end_effector(q) - path.reference((k + 1) * Ts)))
    errs = np.array(errs[10:])  # after 1 s
    assert errs.max() < 2e-3
    assert ctrl.fallbacks == 0


class _Broken:
    Ts = 0.1

    def rollout(self, q0, dq0, V):
        return np.full_like(V, np.nan), np.full_like(V, np.nan)

    def rollout_jac(self, q0, dq0, V):
        raise RuntimeError("model diverged")


def test_failed_solve_falls_back_and_predictor_is_swappable() -> None:
    Ts = 0.1
    cfg = ControllerConfig(Np=5, Nc=1)
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=7.5)
    ctrl = NMPC(cfg, path, NO_OBS, _Broken(), Ts)
    dq = np.array([0.5, -0.2, 0.1, 0.0])
    res = ctrl.step(0.0, np.zeros(4), dq)
    assert res.fallback and res.status == "fallback" and "model diverged" in res.solver_status
    assert np.all(res.V * dq <= 0)  # velocity damping before any good solution
    toy = LinearToyPredictor(Ts)
    ctrl.predictor = toy
    q = inverse_kinematics([0.5, -0.3, 0.5], np.radians([-30, 60, -60, -60]))
    good = ctrl.step(0.1, q, np.zeros(4))
    assert not good.fallback
    ctrl.predictor = _Broken()
    again = ctrl.step(0.2, q, np.zeros(4))
    assert again.fallback and np.allclose(again.V, good.V)  # last good solution, shifted (Nc = 1)
    assert ctrl.fallbacks == 2
