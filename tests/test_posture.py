"""Planned redundancy: the posture plan along the path and the cost's posture term
(numpy and compiled paths), and its effect on the NMPC's redundant degree of freedom."""

from __future__ import annotations

import numpy as np
import pytest
from test_cost import _setup
from test_kernels import OBS as K_OBS
from test_kernels import _close, _numpy_eval, _params, _state

from nmpc.controller import geometry as G
from nmpc.controller.cost import NmpcCost
from nmpc.controller.fastpred import FastPredictor
from nmpc.controller.geometry import Arm
from nmpc.controller.layout import plan_postures
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.controller.predictors import LinearToyPredictor
from nmpc.workflows.schema import ControllerConfig, builtin_workflow


def test_posture_term_value_gradient_and_curvature(rng: np.random.Generator) -> None:
    """With weight W the cost gains W Σ |q - q_ref|²: its value, its gradient (finite
    differences) and its curvature (exact: the toy model is linear in u)."""
    W = 0.7
    _, plain, f0, ref = _setup(5, 2, rng)
    cfg = ControllerConfig(Np=5, Nc=2, Q=1.0, R=0.3, posture_weight=W)
    cost = NmpcCost(cfg, Arm(), plain.obstacles)
    q_ref = rng.normal(0, 0.5, (5, 4))
    u = rng.uniform(-6, 6, 8)
    ev0, q, dq = f0(u, jac=True)
    dq_du = np.zeros((5, 4, 8))  # from the same toy model, by finite differences of q
    h = 1e-6
    for i in range(8):
        e = np.zeros(8)
        e[i] = h
        dq_du[:, :, i] = (f0(u + e)[1] - f0(u - e)[1]) / (2 * h)
    ev = cost.evaluate(q, dq, ref, dq_du, np.zeros((5, 4, 8)), q_ref=q_ref)
    evn = cost.evaluate(q, dq, ref, dq_du, np.zeros((5, 4, 8)))  # no plan: no term
    assert ev.f - evn.f == pytest.approx(W * np.sum((q - q_ref) ** 2), rel=1e-12)
    assert evn.f == pytest.approx(ev0.f, rel=1e-12)

    def term(uu: np.ndarray) -> float:
        return W * float(np.sum((f0(uu)[1] - q_ref) ** 2))

    fd = np.array([(term(u + h * e) - term(u - h * e)) / (2 * h) for e in np.eye(8)])
    np.testing.assert_allclose(ev.grad - evn.grad, fd, rtol=1e-5, atol=1e-8)
    Qf = dq_du.reshape(-1, 8)
    np.testing.assert_allclose(ev.hess - evn.hess, 2 * W * Qf.T @ Qf, rtol=1e-10, atol=1e-12)
    # a zero weight ignores the plan
    off = NmpcCost(cfg.model_copy(update={"posture_weight": 0.0}), Arm(), plain.obstacles)
    assert off.evaluate(q, dq, ref, q_ref=q_ref).f == pytest.approx(evn.f, rel=1e-12)


@pytest.mark.parametrize("Np,Nc", [(5, 2), (10, 3)])
def test_compiled_posture_term_equals_numpy(rng: np.random.Generator, Np: int, Nc: int) -> None:
    cfg = ControllerConfig(
        Np=Np,
        Nc=Nc,
        Q=1.0,
        R=0.3,
        posture_weight=0.3,
        q_min_deg=[-60.0, -20.0, -160.0, -140.0],
        q_max_deg=[60.0, 130.0, 10.0, 70.0],
    )
    cost = NmpcCost(cfg, Arm(), K_OBS)
    for inputs, vel in (("paper", False), ("all_voltages", True)):
        pred = FastPredictor(_params(rng, velocity=vel, inputs=inputs, linear=vel))
        fused = cost.fused(pred, Nc)
        assert fused is not None
        q0, dq0 = _state(rng)
        ref = np.array([0.5, -0.3, 0.5]) + rng.normal(0, 0.1, (Np, 3))
        q_ref = q0 + rng.normal(0, 0.3, (Np, 4))
        u = rng.uniform(-24, 24, 4 * Nc)
        for jac in (False, True):
            ev, _, _ = fused(q0, dq0, ref, u, jac, q_ref)
            ev_ref, _, _ = _numpy_eval(pred, cost, q0, dq0, ref, u, Nc, jac, q_ref)
            ev_none, _, _ = fused(q0, dq0, ref, u, jac)
            assert abs(ev.f - ev_ref.f) <= 1e-12 * abs(ev_ref.f)
            assert ev.f > ev_none.f  # the term is there, and only with a plan
            assert _close(ev.g, ev_ref.g)
            if jac:
                assert _close(ev.grad, ev_ref.grad) and _close(ev.hess, ev_ref.hess)


@pytest.fixture(scope="module")
def paper():
    return builtin_workflow("paper")


def test_plan_is_on_the_path_clear_continuous_and_periodic(paper) -> None:
    from nmpc.controller.closed_loop import start_posture

    q0 = start_posture(paper)
    plan = plan_postures(paper, q0, duration_s=50.0)
    assert plan is not None
    lap = paper.path.lap_time_s
    # the run's two laps and one more, planned from the last posture (the horizon reaches
    # past the run's end): continuous there, not a jump back to where the last lap began
    assert plan.t[0] == 0.0 and plan.t[-1] == pytest.approx(3 * lap)
    eps = 1e-6
    np.testing.assert_allclose(
        plan.posture(2 * lap + eps), plan.posture(2 * lap - eps), rtol=0, atol=1e-4
    )
    assert np.all(np.diff(plan.t) > 0)
    np.testing.assert_array_equal(plan.q[0], q0)
    path = PolylinePath.from_config(paper.path)
    arm = Arm.from_config(paper.plant, paper.controller.link_radius)
    obs = G.Spheres.from_config(paper.obstacles)
    # at its own samples: the end-effector on the moving reference, the links clear
    ee = np.array([G.end_effector(q, arm) for q in plan.q])
    np.testing.assert_allclose(ee, path.reference(plan.t), atol=1e-6)
    clear = np.array([float(G.min_clearance(q, obs, arm)) for q in plan.q])
    assert clear.min() == pytest.approx(plan.min_clearance_m)
    assert clear.min() >= paper.controller.min_clearance - 1e-6
    # the wanted margin where it can: here nowhere below the start posture's clearance
    assert clear.min() >= float(G.min_clearance(q0, obs, arm)) - 1e-3
    # continuous: no joint faster than the velocity bound between samples
    speed = np.abs(np.diff(plan.q, axis=0)).max(axis=1) / np.diff(plan.t)
    assert speed.max() <= np.radians(paper.controller.dq_max_deg_s)
    # interpolated between samples, the last lap repeated beyond the plan
    mid = 0.5 * (plan.t[3] + plan.t[4])
    np.testing.assert_allclose(plan.posture(mid), 0.5 * (plan.q[3] + plan.q[4]))
    np.testing.assert_allclose(plan.posture(plan.t[-1] + 3.0), plan.posture(plan.t[-1] - lap + 3.0))
    assert plan.posture(np.zeros((2, 3))).shape == (2, 3, 4)
    # remembered: the same layout is planned once
    assert plan_postures(paper, q0, duration_s=50.0) is plan


def test_posture_term_steers_the_redundant_degree_of_freedom() -> None:
    """On a fixed target the end-effector has a one-dimensional family of postures: with a
    plan on another member of the family the NMPC moves there while it keeps the target;
    without the term the posture stays where it started."""
    Ts = 0.1
    target = np.array([0.45, 0.1, 0.45])
    path = PolylinePath([target, target + 1e-9], closed=False, lap_time_s=100.0)
    q_start = G.inverse_kinematics(target, np.radians([10, 60, -60, -40]), multi_start=False)
    q_plan = G.inverse_kinematics(target, np.radians([10, 30, -20, -60]), multi_start=False)
    gap0 = float(np.abs(q_plan - q_start).max())
    assert gap0 > np.radians(10)  # two distinct postures on the same point
    results = {}
    for W in (0.0, 0.1):
        cfg = ControllerConfig(Np=5, Nc=2, posture_weight=W, smooth_delta=1e-3)
        toy = LinearToyPredictor(Ts)
        ctrl = NMPC(cfg, path, [], toy, Ts)
        ctrl.posture = lambda t: np.broadcast_to(q_plan, np.shape(t) + (4,))
        q, dq = q_start.copy(), np.zeros(4)
        for k in range(80):
            res = ctrl.step(k * Ts, q, dq)
            q, dq = toy.step(q, dq, res.V)
        results[W] = (
            float(np.abs(q - q_plan).max()),
            float(np.linalg.norm(G.end_effector(q) - target)),
        )
    assert results[0.1][0] < 0.1 * gap0  # steered to the plan
    assert results[0.0][0] > 0.8 * gap0  # no term: no reason to move
    assert results[0.1][1] < 2e-3 and results[0.0][1] < 2e-3  # the target is kept either way


# a random layout (sweep layouts_posture, layout seed 210352714) where the soft-margin
# greedy branch runs into a corner and a hard 3 cm margin does not
_CORNER = {
    "waypoints": [
        [0.550476, -0.312509, 0.490806],
        [0.369005, 0.233117, 0.490806],
        [0.369005, 0.233117, 0.107],
        [0.550476, -0.312509, 0.107],
    ],
    "obstacles": [
        ([0.245931, -0.005052, 0.662262], 0.040453),
        ([0.13602, 0.08593, 0.493163], 0.051326),
        ([0.261727, 0.165345, 0.569751], 0.043967),
        ([0.446443, 0.005686, 0.33567], 0.057821),
    ],
    "q0_deg": [-29.58387328187007, 88.5983441930145, -65.92164634087878, -55.646038740858216],
}


def test_plan_tries_other_branches_before_giving_up(paper) -> None:
    from nmpc.controller.layout import check_layout, layout_workflow

    wf = layout_workflow(paper, _CORNER["waypoints"], True, _CORNER["obstacles"], _CORNER["q0_deg"])
    q0 = np.radians(_CORNER["q0_deg"])
    first = check_layout(wf, q0, samples=121, margin_m=0.0, want_margin_m=0.03)
    assert not first.ok  # the plan's first try fails here
    plan = plan_postures(wf, q0, duration_s=wf.path.lap_time_s)
    assert plan is not None and plan.min_clearance_m >= wf.controller.min_clearance - 1e-6
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    path = PolylinePath.from_config(wf.path)
    ee = np.array([G.end_effector(q, arm) for q in plan.q])
    np.testing.assert_allclose(ee, path.reference(plan.t), atol=1e-6)
