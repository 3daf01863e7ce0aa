"""Jacobian baseline: pseudo-inverse step, null-space projection and clearance
gradient against forward kinematics and finite differences; the voltage
feed-forward and the gravity regressor against the FMU; a short closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.controller import geometry as G
from nmpc.controller.baseline import (
    BaselineGains,
    JacobianController,
    clearance_potential,
    damped_pinv,
)
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import builtin_workflow


@pytest.fixture(scope="module")
def wf():
    return builtin_workflow("paper")


@pytest.fixture(scope="module")
def ctrl(wf) -> JacobianController:
    return JacobianController(wf, PolylinePath.from_config(wf.path))


@pytest.fixture(scope="module")
def q_start(wf, ctrl) -> np.ndarray:
    return G.inverse_kinematics(
        wf.path.waypoints[0], np.deg2rad([0, 60, -90, -30]), ctrl.arm, ctrl.obstacles, 0.05
    )


def _postures(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(np.deg2rad([-90, 20, -150, -120]), np.deg2rad([90, 120, -20, 60]), (n, 4))


def test_damped_pinv_is_the_pseudo_inverse_away_from_singularities(rng) -> None:
    arm = G.Arm()
    for q in _postures(rng, 10):
        _, J = G.end_effector_jac(q, arm)
        if np.sqrt(np.linalg.det(J @ J.T)) > 0.05:
            assert np.allclose(damped_pinv(J), np.linalg.pinv(J), atol=1e-10)
    _, Js = G.end_effector_jac(np.zeros(4), arm)  # stretched arm: rank 2
    assert np.all(np.isfinite(damped_pinv(Js))) and np.abs(damped_pinv(Js)).max() < 1e3


def test_newton_pseudo_inverse_step_lands_on_the_aim_point(ctrl, rng) -> None:
    for q in _postures(rng, 10):
        ee = G.end_effector(q, ctrl.arm)
        aim = ee + rng.normal(0.0, 0.03, 3)
        dq = ctrl.task_increment(q, aim)
        assert np.linalg.norm(G.end_effector(q + dq, ctrl.arm) - aim) < 1e-6 * max(
            1.0, np.linalg.norm(aim - ee)
        )
        # a single undamped pseudo-inverse step already reduces the error
        _, J = G.end_effector_jac(q, ctrl.arm)
        one = np.linalg.pinv(J) @ (aim - ee)
        assert np.linalg.norm(G.end_effector(q + one, ctrl.arm) - aim) < np.linalg.norm(aim - ee)


def test_null_space_motion_leaves_the_end_effector_still_to_first_order(ctrl, q_start) -> None:
    q = q_start.copy()
    dqn = ctrl.null_increment(q)
    assert np.linalg.norm(dqn) > 1e-3  # the paper obstacles are within reach of the potential here
    _, J = G.end_effector_jac(q, ctrl.arm)
    N = np.eye(4) - damped_pinv(J) @ J
    assert np.abs(J @ N).max() < 1e-10
    for eps in (1e-3, 1e-4):  # finite-difference end-effector velocity along the null motion
        v = (G.end_effector(q + eps * dqn, ctrl.arm) - G.end_effector(q - eps * dqn, ctrl.arm)) / (
            2 * eps
        )
        assert np.linalg.norm(v) < 1e-6 * np.linalg.norm(dqn) + 1e-3 * eps


def test_clearance_potential_gradient_vs_finite_differences(ctrl, q_start, rng) -> None:
    d_act = 0.3
    for q in [q_start, *(q_start + rng.normal(0, 0.1, (4, 4)))]:
        _, grad = clearance_potential(q, ctrl.obstacles, ctrl.arm, d_act)
        h = 1e-6
        fd = np.array(
            [
                (
                    clearance_potential(q + h * e, ctrl.obstacles, ctrl.arm, d_act)[0]
                    - clearance_potential(q - h * e, ctrl.obstacles, ctrl.arm, d_act)[0]
                )
                / (2 * h)
                for e in np.eye(4)
            ]
        )
        assert np.allclose(grad, fd, atol=1e-7)


def test_null_space_projection_increases_clearance(wf, q_start) -> None:
    ctrl = JacobianController(wf, PolylinePath.from_config(wf.path), BaselineGains(d_act=0.3))
    q = q_start.copy()
    ee0, d0 = G.end_effector(q, ctrl.arm), ctrl.min_clearance(q)
    for _ in range(10):  # null-space steps only, re-projected onto the end-effector point
        q = q + ctrl.null_increment(q)
        q = q + ctrl.task_increment(q, ee0)
    assert ctrl.min_clearance(q) > d0 + 0.01
    assert np.linalg.norm(G.end_effector(q, ctrl.arm) - ee0) < 1e-9


def test_velocity_limit_keeps_direction(ctrl) -> None:
    v = np.array([20.0, -5.0, 1.0, 0.0])
    out = ctrl.limit_velocity(v)
    assert np.isclose(np.abs(out).max(), np.deg2rad(400.0))
    assert np.allclose(out / np.linalg.norm(out), v / np.linalg.norm(v))
    assert np.array_equal(ctrl.limit_velocity(np.ones(4)), np.ones(4))


def test_bad_input_is_a_user_error(wf, ctrl) -> None:
    with pytest.raises(NmpcError, match="non-finite"):
        ctrl.step(0.0, np.array([0.0, np.nan, 0.0, 0.0]), np.zeros(4))
    with pytest.raises(NmpcError, match="position_gain"):
        BaselineGains(position_gain=0.0)
    with pytest.raises(NmpcError, match="k_null"):
        BaselineGains(k_null=-1.0)
    with pytest.raises(NmpcError, match="reference"):
        JacobianController(wf, object())


# -- against the FMU ---------------------------------------------------------------

Plant = pytest.importorskip("nmpc.plant_fmu.plant").Plant


def test_velocity_feedforward_matches_the_motor_in_the_fmu(wf, ctrl, q_start) -> None:
    """Without gravity and Coulomb friction, V = Kv dq gives the joint speed dq."""
    w = np.array([0.3, -0.2, 0.25, -0.4])
    with Plant(params={**wf.plant.fmu_parameters(), "g": 0.0, "Dd": 0.0}) as plant:
        plant.reset(q_start)
        m = plant.step(ctrl.Kv * w, 0.3)
    assert np.allclose(m.dq, w, rtol=2e-3, atol=1e-4)


def test_gravity_regressor_holds_the_arm_with_the_true_masses(wf, ctrl, q_start) -> None:
    p = wf.plant
    for payload in (0.0, 20.0):
        V = ctrl.gravity_regressor(q_start) @ np.array([p.m2, p.m3, p.m4, payload])
        with Plant(params={**p.fmu_parameters(), "payload_mass": payload}) as plant:
            plant.reset(q_start)
            m = plant.step(V, 0.5)
            m_off = plant.reset(q_start) and plant.step(np.zeros(4), 0.5)
        assert np.abs(m.q - q_start).max() < 2e-3  # held (Coulomb friction smoothing lets it creep)
        assert np.abs(m_off.q - q_start).max() > 10 * np.abs(m.q - q_start).max()


def test_closed_loop_tracks_the_paper_path_from_an_offset_start(wf, q_start) -> None:
    path = PolylinePath.from_config(wf.path)
    ctrl = JacobianController(wf, path)
    q0 = q_start + np.deg2rad([3.0, -3.0, 3.0, 0.0])
    errs, clear = [], []
    with Plant(params=wf.plant.fmu_parameters()) as plant:
        m = plant.reset(q0)
        for k in range(30):
            t = k * wf.Ts
            res = ctrl.step(t, m.q, m.dq)
            assert (
                res.status == "ok" and res.V.shape == (4,) and np.abs(res.V).max() <= wf.plant.V_max
            )
            errs.append(np.linalg.norm(m.ee - path.reference(t)))
            m = plant.step(res.V, wf.Ts)
            clear.append(ctrl.min_clearance(m.q))
    assert errs[0] > 0.02
    assert max(errs[5:]) < 0.01 < errs[0] / 2
    assert min(clear) > wf.controller.min_clearance
    # the load model (gravity regressor + integral) explains the true gravity voltage
    p = wf.plant
    V_true = ctrl.gravity_regressor(m.q) @ np.array([p.m2, p.m3, p.m4, p.payload_mass])
    assert np.abs(ctrl.load_voltage(m.q) - V_true).max() < 0.05


def test_mass_estimate_survives_a_degenerate_step(wf, q_start) -> None:
    """A wound-up (singular or non-finite) covariance skips the RLS step: no exception,
    the estimate stays, and a good step afterwards still moves it."""
    from nmpc.controller.baseline import MotorServo

    servo = MotorServo(wf)
    theta0 = servo.theta.copy()
    servo._P = np.full((4, 4), np.inf)
    servo._update_masses(q_start, np.ones(4))
    assert np.array_equal(servo.theta, theta0)
    servo._P = np.zeros((4, 4)) * np.nan
    servo._update_masses(q_start, np.ones(4))
    assert np.array_equal(servo.theta, theta0)
    servo._P = np.eye(4) * wf.plant.m2**2
    servo._update_masses(q_start, 5.0 * np.ones(4))
    assert np.isfinite(servo.theta).all() and not np.array_equal(servo.theta, theta0)
