"""The NMPC block on an exactly known model (linear toy as plant and predictor)."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc.controller.geometry import Spheres, end_effector, inverse_kinematics
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.controller.predictors import LinearToyPredictor
from nmpc.workflows.schema import ControllerConfig

NO_OBS = Spheres(np.zeros((0, 3)), np.zeros(0))


@pytest.mark.parametrize("solver", ["slsqp", "sqp", "rti"])
def test_tracks_a_straight_segment_at_Ts_0_1_exact_model(solver: str) -> None:
    """Within 2 mm after 1 s, with every solver (rti: one QP per control step)."""
    Ts = 0.1
    cfg = ControllerConfig(Np=10, Nc=2, Q=1.0, R=0.02, solver=solver)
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


@pytest.mark.parametrize("solver", ["slsqp", "rti"])
def test_failed_solve_falls_back_and_predictor_is_swappable(solver: str) -> None:
    Ts = 0.1
    cfg = ControllerConfig(Np=5, Nc=1, solver=solver)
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


class _Biased(LinearToyPredictor):
    """The toy model with constant errors of its position [rad] and velocity [rad/s]
    predictions."""

    def __init__(self, Ts: float, bias: np.ndarray, dq_bias: np.ndarray | float = 0.0) -> None:
        super().__init__(Ts)
        self.bias = bias
        self.dq_bias = dq_bias

    def rollout(self, q0, dq0, V):
        q, dq = super().rollout(q0, dq0, V)
        return q + self.bias, dq + self.dq_bias

    def rollout_jac(self, q0, dq0, V):
        q, dq, a, b = super().rollout_jac(q0, dq0, V)
        return q + self.bias, dq + self.dq_bias, a, b


def test_safety_tube_grows_the_clearance_bound_with_the_measured_model_error() -> None:
    """margin = min(tube_gain * max recent link-point error, tube_max_m); the hard clearance
    rows of the solver then ask min_clearance + margin of the predictions."""
    from nmpc.controller.geometry import link_points

    Ts = 0.1
    obs = Spheres(np.array([[0.3, 0.3, 0.9]]), np.array([0.05]))
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=7.5)
    bias = np.radians([0.0, 2.0, 0.0, 0.0])
    cfg = ControllerConfig(Np=5, Nc=1, tube_gain=2.0, tube_window=3, tube_max_m=0.5)
    toy = LinearToyPredictor(Ts)
    ctrl = NMPC(cfg, path, obs, _Biased(Ts, bias), Ts)
    q, dq = inverse_kinematics([0.5, -0.3, 0.5], np.radians([-30, 60, -60, -60])), np.zeros(4)
    res = ctrl.step(0.0, q, dq)
    assert res.clearance_margin == 0.0  # nothing measured yet
    pred = res.predicted_q
    q, dq = toy.step(q, dq, res.V)  # the true plant: the toy without the bias
    res = ctrl.step(Ts, q, dq)
    e = np.max(np.linalg.norm(link_points(pred) - link_points(q), axis=-1))
    assert e > 1e-3
    assert res.clearance_margin == min(2.0 * e, 0.5)
    assert ctrl.cost.clearance_bound == cfg.min_clearance + res.clearance_margin
    # the bound is a hard row of the solve: the predicted clearance respects it
    assert np.min(res.D_O) >= cfg.min_clearance + res.clearance_margin - 1e-6
    capped = NMPC(cfg.model_copy(update={"tube_max_m": 1e-3}), path, obs, _Biased(Ts, bias), Ts)
    capped.step(0.0, q, dq)
    q2, _ = toy.step(q, dq, np.zeros(4))
    assert capped.step(Ts, q2, np.zeros(4)).clearance_margin == 1e-3
    off = NMPC(cfg.model_copy(update={"tube_gain": 0.0}), path, obs, _Biased(Ts, bias), Ts)
    off.step(0.0, q, dq)
    assert off.step(Ts, q2, np.zeros(4)).clearance_margin == 0.0


@pytest.mark.parametrize("solver", ["slsqp", "sqp"])
def test_velocity_tube_lowers_the_velocity_bound_by_the_measured_velocity_error(
    solver: str,
) -> None:
    """margin = min(velocity_tube_gain * max recent |dq pred - dq| (over the joints),
    velocity_tube_max_deg_s); the predicted velocities then keep that far under the bound
    (hard rows); reset and gain 0 leave the bound as configured."""
    Ts = 0.1
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=3.0)
    bias = np.radians([0.0, 20.0, 0.0, -5.0])
    cfg = ControllerConfig(
        Np=5, Nc=1, solver=solver, dq_max_deg_s=60.0, velocity_tube_gain=1.5,
        velocity_tube_max_deg_s=25.0,
    )  # fmt: skip
    toy = LinearToyPredictor(Ts)
    ctrl = NMPC(cfg, path, [], _Biased(Ts, 0.0, bias), Ts)
    q, dq = inverse_kinematics([0.5, -0.3, 0.5], np.radians([-30, 60, -60, -60])), np.zeros(4)
    res = ctrl.step(0.0, q, dq)
    assert res.velocity_margin_deg_s == 0.0  # nothing measured yet
    dq_pred = res.dq_pred[0].copy()
    q, dq = toy.step(q, dq, res.V)  # the true plant: the toy without the bias
    res = ctrl.step(Ts, q, dq)
    e = float(np.max(np.abs(dq_pred - dq)))
    assert e > np.radians(10.0)  # the model errs
    expect = min(1.5 * e, np.radians(25.0))
    assert expect == np.radians(25.0)  # capped
    assert ctrl.velocity_margin == pytest.approx(expect, abs=1e-15)
    assert res.velocity_margin_deg_s == pytest.approx(25.0)
    assert np.all(np.abs(res.dq_pred) <= np.radians(60.0) - expect + 1e-6)
    ctrl.reset()
    assert ctrl.cost.velocity_margin == 0.0
    off = NMPC(
        cfg.model_copy(update={"velocity_tube_gain": 0.0}), path, [], _Biased(Ts, 0.0, bias), Ts
    )
    off.step(0.0, q, dq)
    assert off.step(Ts, q, dq).velocity_margin_deg_s == 0.0


def test_joint_tube_tightens_the_joint_bounds_by_the_measured_joint_error() -> None:
    """margin_i = min(joint_tube_gain * max recent |q_i pred - q_i|, joint_tube_max_deg), per
    joint; the predictions then keep that far inside the bounds (hard rows)."""
    Ts = 0.1
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=7.5)
    bias = np.radians([0.0, 2.0, 0.0, -0.5])
    lo, hi = (-60.0, -20.0, -160.0, -140.0), (60.0, 130.0, 10.0, 70.0)
    cfg = ControllerConfig(
        Np=5, Nc=1, q_min_deg=lo, q_max_deg=hi, joint_tube_gain=2.0, joint_tube_max_deg=3.0
    )
    toy = LinearToyPredictor(Ts)
    ctrl = NMPC(cfg, path, [], _Biased(Ts, bias), Ts)
    q, dq = inverse_kinematics([0.5, -0.3, 0.5], np.radians([-30, 60, -60, -60])), np.zeros(4)
    res = ctrl.step(0.0, q, dq)
    assert res.joint_margin_deg == 0.0  # nothing measured yet
    pred = res.predicted_q
    q, dq = toy.step(q, dq, res.V)
    res = ctrl.step(Ts, q, dq)
    expect = np.minimum(2.0 * np.abs(pred - q), np.radians(3.0))
    assert expect[1] == np.radians(3.0) and 0.0 < expect[3] < np.radians(3.0)  # capped / not
    np.testing.assert_allclose(ctrl.joint_margin, expect, rtol=0, atol=1e-15)
    assert res.joint_margin_deg == pytest.approx(3.0)
    b_lo, b_hi = ctrl.cost.joint_bounds
    np.testing.assert_allclose(b_lo, np.radians(lo) + expect)
    np.testing.assert_allclose(b_hi, np.radians(hi) - expect)
    assert np.all(res.q_pred <= b_hi + 1e-6) and np.all(res.q_pred >= b_lo - 1e-6)
    ctrl.reset()
    assert ctrl.cost.joint_bounds[1].tolist() == np.radians(hi).tolist()
    off = NMPC(cfg.model_copy(update={"joint_tube_gain": 0.0}), path, [], _Biased(Ts, bias), Ts)
    off.step(0.0, q, dq)
    assert off.step(Ts, q, dq).joint_margin_deg == 0.0


def test_voltage_box_bounds_each_joint_inside_V_max() -> None:
    """``V_box``: a start 8 cm off the path asks for large voltages; each joint's voltage
    stays within its own bound (and the run without the box goes beyond them)."""
    Ts = 0.1
    box = np.array([2.0, 3.0, 1.5, 2.5])
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=7.5)
    q0 = inverse_kinematics([0.5, -0.2, 0.42], np.radians([-30, 60, -60, -60]))
    peak = {}
    for vb in (None, tuple(box)):
        toy = LinearToyPredictor(Ts)
        cfg = ControllerConfig(Np=10, Nc=3, Q=1.0, R=0.02, V_box=vb)
        ctrl = NMPC(cfg, path, NO_OBS, toy, Ts)
        np.testing.assert_allclose(ctrl.ub, np.tile(box if vb else np.full(4, 24.0), 3))
        q, dq, Vs = q0.copy(), np.zeros(4), []
        for k in range(20):
            res = ctrl.step(k * Ts, q, dq)
            assert not res.fallback
            Vs.append(np.abs(res.V_seq).max(axis=0))
            q, dq = toy.step(q, dq, res.V)
        peak[vb is not None] = np.max(Vs, axis=0)
    assert np.all(peak[True] <= box + 1e-9)
    assert np.any(peak[False] > box * 1.5)


@pytest.mark.parametrize("solver", ["sqp", "slsqp"])
def test_restart_after_a_cost_jump_keeps_the_better_feasible_optimum(
    solver: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``restart_cost_ratio``: where the warm-started optimum's cost rose by more than
    (ratio - 1) times the magnitude of the previous step's, the step is solved again from the velocity-damping input and
    the lower-cost feasible optimum is taken (an infeasible one never wins); below the
    ratio, and with the option off, one solve only. The solver is scripted by its start."""
    from nmpc.controller.cost import CostEval
    from nmpc.controller.solver import SolveResult

    Ts = 0.1
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=7.5)
    q = inverse_kinematics([0.5, -0.3, 0.5], np.radians([-30, 60, -60, -60]))
    dq = np.array([0.3, -0.2, 0.1, 0.0])
    for ratio, script, want_f, want_calls in [
        (2.0, {"warm": (5.0, 0.0), "damp": (3.0, 0.0)}, 3.0, 2),  # jump: the better one
        (2.0, {"warm": (5.0, 0.0), "damp": (8.0, 0.0)}, 5.0, 2),  # jump: the warm one stays
        (2.0, {"warm": (5.0, 0.0), "damp": (1.0, 0.5)}, 5.0, 2),  # infeasible never wins
        (10.0, {"warm": (5.0, 0.0), "damp": (1.0, 0.0)}, 5.0, 1),  # no jump
        (0.0, {"warm": (5.0, 0.0), "damp": (1.0, 0.0)}, 5.0, 1),  # off
    ]:
        ctrl = NMPC(
            ControllerConfig(Np=5, Nc=1, solver=solver, restart_cost_ratio=ratio),
            path,
            NO_OBS,
            LinearToyPredictor(Ts),
            Ts,
        )
        ctrl.step(0.0, q, np.zeros(4))  # a first, real solve: its cost is the reference
        f0 = ctrl._f_prev
        assert np.isfinite(f0) and f0 != 0.0
        damp = ctrl._damping(dq)
        calls: list[str] = []

        def scripted(evaluate, u0, q_, dq_, ref, q_ref, damp=damp, script=script, f0=f0):
            which = "damp" if np.allclose(u0, damp) else "warm"
            calls.append(which)
            scale, viol = script[which]
            ev = evaluate(u0, False)
            ev = CostEval(f=f0 + (scale - 1.0) * abs(f0), g=ev.g, D_P=ev.D_P, D_O=ev.D_O)
            return SolveResult(u0.copy(), ev.f, ev, "converged", 1, True, viol)

        monkeypatch.setattr(ctrl, "_solve", scripted)
        res = ctrl.step(Ts, q, dq)
        assert len(calls) == want_calls and calls[0] == "warm"
        assert res.cost == pytest.approx(f0 + (want_f - 1.0) * abs(f0))
        assert ctrl.restarts == want_calls - 1
