"""The split real-time iteration (``[controller] rti_prepare``): the kernels' derivatives
w.r.t. the initial state against central differences, the feedback QP against the Python
QP at the measured state, its first-order correction, and the controller's bookkeeping
(the prepared step is the one-phase step where the prediction is exact; a surprise
relinearises; a failure falls back)."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc.controller import fastpred
from nmpc.controller import solver as slv
from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import builtin_workflow

pytestmark = pytest.mark.skipif(
    fastpred._kernels() is None, reason="the compiled kernels need numba"
)


def _predictor(rng: np.random.Generator, Ts: float, velocity: bool) -> FastPredictor:
    no = 2 if velocity else 1
    return FastPredictor(
        NetParams(
            weights=(rng.normal(0, 0.5, (4, 10, 9)), rng.normal(0, 0.3, (4, no, 10))),
            biases=(rng.normal(0, 0.1, (4, 10)), np.zeros((4, no))),
            x_mean=np.zeros((4, 9)),
            x_std=np.r_[10.0, [1.0] * 8] * np.ones((4, 9)),
            y_mean=np.zeros((4, no)),
            y_std=np.full((4, no), 0.05 if not velocity else 0.02),
            Ts=Ts,
            predict_velocity=velocity,
        )
    )


def _controller(Np: int, Nc: int, seed: int, velocity: bool = False, **cfg):
    wf = builtin_workflow("paper")
    path = PolylinePath.from_config(wf.path)
    rng = np.random.default_rng(seed)
    pred = _predictor(rng, wf.Ts, velocity)
    c = wf.controller.model_copy(
        update={"solver": "rti", "rti_prepare": True, "Np": Np, "Nc": Nc, **cfg}
    )
    return wf, path, rng, pred, NMPC(c, path, wf.obstacles, pred, wf.Ts)


def _state(wf, rng):
    q = np.radians(wf.simulate.q0_deg) + rng.normal(0, 0.05, 4)
    return q, rng.normal(0, 0.05, 4)


@pytest.mark.parametrize("velocity", [False, True])
@pytest.mark.parametrize(("Np", "Nc"), [(5, 1), (10, 2)])
def test_state_derivatives_equal_central_differences(velocity: bool, Np: int, Nc: int) -> None:
    """``G[:, 4 Nc:]`` and ``grad[4 Nc:]`` of the augmented evaluation are the derivatives of
    the constraints and the cost w.r.t. the initial internal state; its input block is the
    plain evaluation's."""
    wf, path, rng, pred, ctrl = _controller(Np, Nc, seed=Np + Nc, velocity=velocity)
    phases = slv.compiled_rti(ctrl.cost, pred, Nc)
    fused = ctrl.cost.fused(pred, Nc)
    assert phases is not None and fused is not None
    nu = 4 * Nc
    for k in range(4):
        q, dq = _state(wf, rng)
        ref = np.asarray(path.reference(k * wf.Ts + wf.Ts * np.arange(1, Np + 1)))
        u = np.clip(rng.normal(0, 3.0, nu), ctrl.lb, ctrl.ub)
        assert phases.prepare(q, dq, ref, u, ctrl.lb, ctrl.ub)
        qh, dqh, d_scale, u_lin, _, _, grad_u, Hus, g, Js, Am, _, _, _ = phases._prep
        ev = fused(q, dq, ref, u, True)[0]
        np.testing.assert_allclose(grad_u, ev.grad, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Am[: g.size], ev.jac_g, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(g, ev.g, rtol=1e-13, atol=1e-15)
        assert d_scale == (1.0 if velocity else wf.Ts)
        h = 1e-5
        Jfd, gfd = np.empty_like(Js), np.empty(8)
        for i in range(8):
            e = np.zeros(8)
            e[i] = h
            q1, dq1 = q + e[:4], dq + e[4:] / d_scale
            q2, dq2 = q - e[:4], dq - e[4:] / d_scale
            a, b = fused(q1, dq1, ref, u, False)[0], fused(q2, dq2, ref, u, False)[0]
            Jfd[:, i] = (a.g - b.g) / (2 * h)
            gfd[i] = (a.f - b.f) / (2 * h)
        assert np.max(np.abs(Js - Jfd)) <= 1e-6 * max(1.0, np.max(np.abs(Jfd)))
        grad_s = phases._bufs[next(iter(phases._bufs))][5][nu:]
        assert np.max(np.abs(grad_s - gfd)) <= 1e-6 * max(1.0, np.max(np.abs(gfd)))
        # the Gauss-Newton matrix over inputs and state is symmetric positive semidefinite
        H = phases._bufs[next(iter(phases._bufs))][6]
        np.testing.assert_allclose(H, H.T, rtol=0, atol=1e-10 * np.max(np.abs(H)))
        assert np.linalg.eigvalsh(H).min() >= -1e-9 * np.linalg.eigvalsh(H).max()
        np.testing.assert_allclose(H[:nu, nu:], Hus, rtol=0, atol=0)


def _python_qp_step(ev, u0, lb, ub, floor=1e-4):
    """The QP of one Gauss-Newton SQP iteration at ``u0`` with the Python QP code."""
    nu, ng = u0.size, ev.g.size
    T, G = slv._convexify(ev.hess, floor)
    A, b = slv._qp_rows(ng, nu)
    A[:ng] = ev.jac_g
    b[:ng] = -ev.g
    b[ng : ng + nu] = lb - u0
    b[ng + nu :] = u0 - ub
    sol = slv._qp_step(T, G, ev.grad, A, b, ng, np.zeros(0, dtype=np.int64), 1e3)
    assert sol is not None
    return np.clip(u0 + sol[0], lb, ub)


@pytest.mark.parametrize(("Np", "Nc"), [(5, 1), (5, 2), (10, 2)])
def test_feedback_at_the_predicted_state_is_the_qp_at_the_measured_one(Np: int, Nc: int) -> None:
    wf, path, rng, pred, ctrl = _controller(Np, Nc, seed=3)
    phases = slv.compiled_rti(ctrl.cost, pred, Nc)
    fused = ctrl.cost.fused(pred, Nc)
    assert phases is not None and fused is not None
    for k in range(8):
        q, dq = _state(wf, rng)
        ref = np.asarray(path.reference(k * wf.Ts + wf.Ts * np.arange(1, Np + 1)))
        u0 = np.clip(rng.normal(0, 3.0, 4 * Nc), ctrl.lb, ctrl.ub)
        assert phases.prepare(q, dq, ref, u0, ctrl.lb, ctrl.ub, hess_floor=1e-4)
        u = phases.feedback(q, dq)
        assert u is not None and not phases.ready
        want = _python_qp_step(fused(q, dq, ref, u0, True)[0], u0, ctrl.lb, ctrl.ub)
        np.testing.assert_allclose(u, want, rtol=0, atol=1e-9)


def _numpy_linearisation(ctrl, fused, q, dq, ref, u, d_scale, h=1e-6):
    """The cost's numpy code (``NmpcCost.evaluate``) on Jacobians w.r.t. ``[u, s0]`` taken by
    central differences of the rollout: an independent Gauss-Newton matrix over inputs and
    initial state, gradient and constraint Jacobian."""
    nu = u.size
    _, qp, dqp = fused(q, dq, ref, u, False)
    dQ = np.empty((*qp.shape, nu + 8))
    dD = np.empty_like(dQ)
    for i in range(nu + 8):
        e = np.zeros(nu + 8)
        e[i] = h
        a = fused(q + e[nu : nu + 4], dq + e[nu + 4 :] / d_scale, ref, u + e[:nu], False)
        b = fused(q - e[nu : nu + 4], dq - e[nu + 4 :] / d_scale, ref, u - e[:nu], False)
        dQ[..., i] = (a[1] - b[1]) / (2 * h)
        dD[..., i] = (a[2] - b[2]) / (2 * h)
    return ctrl.cost.evaluate(qp, dqp, ref, dQ, dD)


def test_feedback_is_the_gauss_newton_qp_in_inputs_and_state() -> None:
    """Off the prediction by ``ds``, the feedback solves the QP of the Gauss-Newton model in
    inputs and initial state with the state fixed at the measurement: checked against the
    numpy cost on difference Jacobians and the Python QP. And it is nearer the QP at the
    measured state than the uncorrected prepared QP."""
    Np, Nc = 10, 2
    nu = 4 * Nc
    wf, path, rng, pred, ctrl = _controller(Np, Nc, seed=5)
    phases = slv.compiled_rti(ctrl.cost, pred, Nc)
    fused = ctrl.cost.fused(pred, Nc)
    assert phases is not None and fused is not None
    ratios = []
    for k in range(8):
        q, dq = _state(wf, rng)
        ref = np.asarray(path.reference(k * wf.Ts + wf.Ts * np.arange(1, Np + 1)))
        u0 = np.clip(rng.normal(0, 1.0, nu), ctrl.lb, ctrl.ub)
        ds = rng.normal(0, np.radians(0.2), 8)
        qh, dqh = q - ds[:4], dq - ds[4:] / wf.Ts
        assert phases.prepare(qh, dqh, ref, u0, ctrl.lb, ctrl.ub)
        ev = _numpy_linearisation(ctrl, fused, qh, dqh, ref, u0, wf.Ts)
        assert ev.hess is not None and ev.grad is not None and ev.jac_g is not None
        np.testing.assert_allclose(
            phases._prep[7], ev.hess[:nu, nu:], rtol=0, atol=1e-5 * np.abs(ev.hess).max()
        )
        u = phases.feedback(q, dq)
        assert u is not None
        lin = type(ev)(
            f=ev.f,
            g=ev.g + ev.jac_g[:, nu:] @ ds,
            D_P=ev.D_P,
            D_O=ev.D_O,
            grad=ev.grad[:nu] + ev.hess[:nu, nu:] @ ds,
            hess=ev.hess[:nu, :nu],
            jac_g=ev.jac_g[:, :nu],
        )
        np.testing.assert_allclose(u, _python_qp_step(lin, u0, ctrl.lb, ctrl.ub), atol=2e-5)
        want = _python_qp_step(fused(q, dq, ref, u0, True)[0], u0, ctrl.lb, ctrl.ub)
        uncorrected = _python_qp_step(fused(qh, dqh, ref, u0, True)[0], u0, ctrl.lb, ctrl.ub)
        e_un = np.max(np.abs(uncorrected - want))
        if e_un > 1e-6:
            ratios.append(np.max(np.abs(u - want)) / e_un)
    assert len(ratios) >= 6
    # these random nets are far from Gauss-Newton's assumption (its Hessian is off the
    # exact one by about 100 %), yet the correction removes more than half the error
    assert np.median(ratios) < 0.6, ratios


def _plant_step(pred: FastPredictor, q, dq, V):
    Q, D = pred.rollout(q, dq, np.asarray(V, dtype=float)[None])
    return Q[0], D[0]


@pytest.mark.parametrize("velocity", [False, True])
def test_exact_model_split_steps_are_the_one_phase_qp_steps(velocity: bool) -> None:
    """With the predictor as the plant the prepared prediction is the measurement: every
    step after the first is prepared (none relinearised) and gives the QP step at the
    measured state; a step off the prediction by more than ``rti_relinearise_deg`` is
    prepared again at the measurement."""
    Np, Nc = 5, 2
    wf, path, rng, pred, ctrl = _controller(Np, Nc, seed=11, velocity=velocity)
    fused = ctrl.cost.fused(pred, Nc)
    assert fused is not None
    q, dq = np.radians(wf.simulate.q0_deg), np.zeros(4)
    u_prev = np.zeros(4 * Nc)
    for k in range(12):
        t = k * wf.Ts
        u0 = np.clip(ctrl._shift(u_prev), ctrl.lb, ctrl.ub)
        ref = np.asarray(path.reference(t + wf.Ts * np.arange(1, Np + 1)))
        want = _python_qp_step(fused(q, dq, ref, u0, True)[0], u0, ctrl.lb, ctrl.ub)
        res = ctrl.step(t, q, dq)
        assert not res.fallback
        assert res.solver_status == ("rti_measured" if k == 0 else "rti")
        np.testing.assert_allclose(res.V_seq.ravel(), want, rtol=0, atol=1e-8)
        assert res.prepare_time_s > 0.0
        u_prev = res.V_seq.ravel()
        q, dq = _plant_step(pred, q, dq, res.V)
        np.testing.assert_allclose(res.predicted_q, q, rtol=0, atol=1e-12)
    assert ctrl.relinearisations == 1
    # a surprise: the measurement 1 deg off the prediction
    q_off = q + np.radians([0.0, 1.0, 0.0, 0.0])
    t = 12 * wf.Ts
    u0 = np.clip(ctrl._shift(u_prev), ctrl.lb, ctrl.ub)
    ref = np.asarray(path.reference(t + wf.Ts * np.arange(1, Np + 1)))
    want = _python_qp_step(fused(q_off, dq, ref, u0, True)[0], u0, ctrl.lb, ctrl.ub)
    res = ctrl.step(t, q_off, dq)
    assert res.solver_status == "rti_measured" and ctrl.relinearisations == 2
    np.testing.assert_allclose(res.V_seq.ravel(), want, rtol=0, atol=1e-8)
    # a step at another time than the prepared one is prepared again too
    res = ctrl.step(t + 5 * wf.Ts, q_off, dq)
    assert res.solver_status == "rti_measured" and ctrl.relinearisations == 3
    ctrl.reset()
    assert ctrl.step(0.0, q, dq).solver_status == "rti_measured"


def test_split_rti_falls_back_on_a_broken_model_and_recovers() -> None:
    wf, path, rng, pred, ctrl = _controller(5, 1, seed=2)
    q, dq = np.radians(wf.simulate.q0_deg), np.array([0.2, -0.1, 0.0, 0.1])
    good = ctrl.step(0.0, q, dq)
    assert not good.fallback
    p = pred.params
    broken = NetParams(**{**p.__dict__, "biases": (p.biases[0], np.full((4, 1), np.nan))})
    pred.set_params(broken)
    bad = ctrl.step(wf.Ts, q, dq)
    assert bad.fallback and bad.solver_status == "non_finite"
    assert np.allclose(bad.V, good.V)  # the last good solution, shifted (Nc = 1)
    pred.set_params(p)
    again = ctrl.step(2 * wf.Ts, q, dq)
    assert not again.fallback and again.solver_status == "rti_measured"
    assert ctrl.fallbacks == 1


def test_without_the_compiled_evaluation_rti_runs_in_one_phase() -> None:
    wf, path, rng, pred, ctrl = _controller(5, 1, seed=4)
    ctrl.use_kernels = False
    q, dq = np.radians(wf.simulate.q0_deg), np.zeros(4)
    res = ctrl.step(0.0, q, dq)
    assert not res.fallback and res.prepare_time_s == 0.0
    assert res.solver_status in ("rti", "converged", "line_search")
    assert not ctrl.prepare(wf.Ts, q, dq)


def _toy_as_nets(Ts: float) -> tuple[FastPredictor, object]:
    """``LinearToyPredictor`` written as nets (a linear term, silent hidden layer), so that
    the compiled evaluation runs it: the exactly known model of the straight-segment test."""
    from nmpc.controller.predictors import LinearToyPredictor

    toy = LinearToyPredictor(Ts)
    lin = np.zeros((4, 2, 9))
    for i in range(4):
        lin[i, 0, 0], lin[i, 0, 5 + i] = toy._b[i], toy._a[i]  # dq+ = q + a dq + b V
        lin[i, 1, 0], lin[i, 1, 5 + i] = toy._c[i], toy._e[i] - 1.0  # ddq = (e - 1) dq + c V
    p = NetParams(
        weights=(np.zeros((4, 3, 9)), np.zeros((4, 2, 3))),
        biases=(np.zeros((4, 3)), np.zeros((4, 2))),
        x_mean=np.zeros((4, 9)),
        x_std=np.ones((4, 9)),
        y_mean=np.zeros((4, 2)),
        y_std=np.ones((4, 2)),
        Ts=Ts,
        predict_velocity=True,
        linear=lin,
    )
    return FastPredictor(p), toy


def test_split_rti_tracks_a_straight_segment_at_Ts_0_1_exact_model() -> None:
    """Within 2 mm after 1 s (the one-phase RTI's test, tests/test_nmpc.py), prepared at
    every step after the first."""
    from nmpc.controller.geometry import Spheres, end_effector, inverse_kinematics
    from nmpc.workflows.schema import ControllerConfig

    Ts = 0.1
    pred, toy = _toy_as_nets(Ts)
    cfg = ControllerConfig(Np=10, Nc=2, Q=1.0, R=0.02, solver="rti", rti_prepare=True)
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=7.5)
    ctrl = NMPC(cfg, path, Spheres(np.zeros((0, 3)), np.zeros(0)), pred, Ts)
    q, dq = inverse_kinematics([0.5, -0.3, 0.5], np.radians([-30, 60, -60, -60])), np.zeros(4)
    errs = []
    for k in range(45):
        res = ctrl.step(k * Ts, q, dq)
        assert not res.fallback and np.all(np.abs(res.V) <= 24.0)
        q, dq = toy.step(q, dq, res.V)
        np.testing.assert_allclose(res.predicted_q, q, rtol=0, atol=1e-12)  # the exact model
        errs.append(np.linalg.norm(end_effector(q) - path.reference((k + 1) * Ts)))
    assert max(errs[10:]) < 2e-3
    assert ctrl.relinearisations == 1 and ctrl.fallbacks == 0


def test_a_failed_preparation_keeps_the_steps_input_and_the_next_step_prepares_again(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    wf, path, rng, pred, ctrl = _controller(5, 1, seed=6)
    q, dq = np.radians(wf.simulate.q0_deg), np.zeros(4)
    first = ctrl.step(0.0, q, dq)
    assert not first.fallback
    phases = ctrl._rti_phases()
    assert phases is not None and phases.ready
    real = phases.prepare

    def broken(*a, **k):
        raise np.linalg.LinAlgError("eigh did not converge")

    monkeypatch.setattr(phases, "prepare", broken)
    q1, dq1 = _plant_step(pred, q, dq, first.V)
    res = ctrl.step(wf.Ts, q1, dq1)  # its feedback is the prepared one; preparing next fails
    assert not res.fallback and res.solver_status == "rti" and not phases.ready
    monkeypatch.setattr(phases, "prepare", real)
    q2, dq2 = _plant_step(pred, q1, dq1, res.V)
    again = ctrl.step(2 * wf.Ts, q2, dq2)
    assert not again.fallback and again.solver_status == "rti_measured"
