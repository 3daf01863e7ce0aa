"""The compiled SQP (:mod:`nmpc.controller._solver_kernels`) against the Python SQP it
ports (:func:`nmpc.controller.solver.solve_sqp`), on the same fused evaluation: same
decisions, same optimum, same reports; and the controller's use of it."""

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


def _random_predictor(Ts: float, rng: np.random.Generator) -> FastPredictor:
    return FastPredictor(
        NetParams(
            weights=(rng.normal(0, 0.5, (4, 10, 9)), rng.normal(0, 0.3, (4, 1, 10))),
            biases=(rng.normal(0, 0.1, (4, 10)), np.zeros((4, 1))),
            x_mean=np.zeros((4, 9)),
            x_std=np.r_[10.0, [1.0] * 8] * np.ones((4, 9)),
            y_mean=np.zeros((4, 1)),
            y_std=np.full((4, 1), 0.05),
            Ts=Ts,
        )
    )


def _setup(Np: int, Nc: int, seed: int, **cfg_update):
    wf = builtin_workflow("paper")
    path = PolylinePath.from_config(wf.path)
    rng = np.random.default_rng(seed)
    pred = _random_predictor(wf.Ts, rng)
    cfg = wf.controller.model_copy(update={"solver": "sqp", "Np": Np, "Nc": Nc, **cfg_update})
    ctrl = NMPC(cfg, path, wf.obstacles, pred, wf.Ts)
    return wf, path, rng, pred, ctrl


def _states(wf, path, rng, Np: int, Nc: int, n: int):
    q_start = np.radians(wf.simulate.q0_deg)
    for k in range(n):
        q = q_start + rng.normal(0, 0.05, 4)
        dq = rng.normal(0, 0.05, 4)
        ref = np.asarray(path.reference(k * wf.Ts + wf.Ts * np.arange(1, Np + 1)))
        yield q, dq, ref, rng.normal(0, 3.0, 4 * Nc)


@pytest.mark.parametrize(("Np", "Nc"), [(5, 1), (5, 2), (10, 1), (10, 2)])
def test_compiled_sqp_reaches_the_python_sqp_optimum(Np: int, Nc: int) -> None:
    wf, path, rng, pred, ctrl = _setup(Np, Nc, seed=Np + Nc)
    fused = ctrl.cost.fused(pred, Nc)
    solve = slv.compiled_sqp(ctrl.cost, pred, Nc)
    assert fused is not None and solve is not None
    same_optimum = same_iterations = 0
    n = 12
    for q, dq, ref, u0 in _states(wf, path, rng, Np, Nc, n):

        def ev(u, jac, q=q, dq=dq, ref=ref):
            return fused(q, dq, ref, u, jac)[0]

        for kkt_tol in (None, 1e-6):
            a = slv.solve_sqp(ev, u0, ctrl.lb, ctrl.ub, kkt_tol=kkt_tol)
            b, qb, dqb = solve(q, dq, ref, u0, ctrl.lb, ctrl.ub, kkt_tol=kkt_tol)
            if b.f == pytest.approx(a.f, rel=1e-8, abs=1e-12):
                assert b.status == a.status and b.converged == a.converged
                assert b.max_violation == pytest.approx(a.max_violation, rel=1e-6, abs=1e-9)
                same_optimum += 1
                same_iterations += b.iterations == a.iterations
            else:
                # these problems are multimodal and some starts sit on a ridge: the Python SQP
                # itself, started 1e-15 (relative) away, then ends in another local minimum;
                # the compiled one must end in one of those
                others = [
                    slv.solve_sqp(ev, u0 * (1.0 + eps), ctrl.lb, ctrl.ub, kkt_tol=kkt_tol)
                    for eps in (1e-15, -1e-15, 2e-15, -2e-15, 1e-14, -1e-14)
                ]
                c = min(others, key=lambda o: abs(o.f - b.f))
                assert abs(c.f - b.f) <= 1e-8 * abs(b.f), (b.f, a.f, [o.f for o in others])
                assert b.status == c.status
                assert b.max_violation == pytest.approx(c.max_violation, rel=1e-6, abs=1e-9)
            # the reported evaluation and predictions are those at the returned u
            ref_ev, q_at, dq_at = fused(q, dq, ref, b.u, True)
            assert b.f == pytest.approx(ref_ev.f, rel=1e-12, abs=1e-15)
            np.testing.assert_allclose(b.ev.g, ref_ev.g, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(qb, q_at, rtol=0, atol=1e-13)
            np.testing.assert_allclose(dqb, dq_at, rtol=0, atol=1e-12)
            assert b.ev.grad is not None
            np.testing.assert_allclose(b.ev.grad, ref_ev.grad, rtol=1e-10, atol=1e-12)
    assert same_optimum >= 2 * n - 2
    # a tie decided at rounding level may add or save an iteration, rarely
    assert same_iterations >= same_optimum - 2


@pytest.mark.parametrize(("Np", "Nc"), [(5, 1), (10, 2)])
def test_compiled_rti_is_the_python_real_time_iteration(Np: int, Nc: int) -> None:
    wf, path, rng, pred, ctrl = _setup(Np, Nc, seed=7)
    fused = ctrl.cost.fused(pred, Nc)
    solve = slv.compiled_sqp(ctrl.cost, pred, Nc)
    assert fused is not None and solve is not None
    for q, dq, ref, u0 in _states(wf, path, rng, Np, Nc, 15):

        def ev(u, jac, q=q, dq=dq, ref=ref):
            return fused(q, dq, ref, u, jac)[0]

        a = slv.solve_rti(ev, u0, ctrl.lb, ctrl.ub, hess_floor=1e-4)
        b, qb, _ = solve(q, dq, ref, u0, ctrl.lb, ctrl.ub, rti=True, hess_floor=1e-4)
        assert b.status == a.status and b.iterations == a.iterations == 1
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-9)
        assert b.f == pytest.approx(a.f, rel=1e-10, abs=1e-14)
        np.testing.assert_allclose(qb, fused(q, dq, ref, b.u, False)[1], atol=1e-13)


def test_compiled_qp_matches_the_python_dual_active_set() -> None:
    from nmpc.controller import _solver_kernels as sk

    rng = np.random.default_rng(3)
    infeasible = 0
    for trial in range(60):
        n = int(rng.integers(2, 9))
        m = int(rng.integers(1, 40))
        L = rng.normal(size=(n, n))
        G = L @ L.T + 0.1 * np.eye(n)
        T, _ = slv._convexify(G, 0.0)
        c = rng.normal(size=n)
        A = rng.normal(size=(m, n))
        b = rng.normal(size=m) * (3.0 if trial % 3 == 0 else 0.5)
        xa, la, sa = slv._qp_dual(T, c, A, b)
        xb, lb_, sb = sk._qp_dual(T, c, A, b, 200)
        assert sb == sa
        if sa == slv.QP_OK:
            np.testing.assert_allclose(xb, xa, rtol=1e-9, atol=1e-9)
            assert la is not None
            np.testing.assert_allclose(lb_, la, rtol=1e-8, atol=1e-9)
            # and it is the QP's KKT point: feasible, stationary, complementary
            assert np.min(A @ xb - b) >= -1e-9
            np.testing.assert_allclose(G @ xb + c, A.T @ lb_, atol=1e-8)
            assert abs(lb_ @ (A @ xb - b)) <= 1e-8
        else:
            infeasible += 1
    assert 0 < infeasible < 60  # both kinds were exercised


def test_compiled_sqp_reports_non_finite_and_the_controller_falls_back() -> None:
    wf, path, rng, pred, ctrl = _setup(5, 1, seed=1)
    p = pred.params
    w1, w2 = p.weights
    bad = NetParams(
        weights=(w1, np.full_like(w2, np.nan)),
        biases=p.biases,
        x_mean=p.x_mean,
        x_std=p.x_std,
        y_mean=p.y_mean,
        y_std=p.y_std,
        Ts=p.Ts,
    )
    pred.set_params(bad)
    solve = slv.compiled_sqp(ctrl.cost, pred, 1)
    assert solve is not None
    q = np.radians(wf.simulate.q0_deg)
    ref = np.asarray(path.reference(wf.Ts * np.arange(1, 6)))
    res, _, _ = solve(q, np.zeros(4), ref, np.zeros(4), ctrl.lb, ctrl.ub)
    assert res.status == "non_finite" and not res.converged and res.max_violation == np.inf
    r = ctrl.step(0.0, q, np.zeros(4))
    assert r.fallback and r.solver_status == "non_finite" and np.all(np.isfinite(r.V))


@pytest.mark.parametrize("solver", ["sqp", "rti"])
def test_controller_steps_the_same_with_and_without_the_compiled_solver(solver: str) -> None:
    """Closed loop on the paper path against a fixed (random-weight) model: the controller
    with the compiled SQP and the one running the Python SQP on the compiled evaluation
    reach the same costs."""
    wf, path, rng, pred, a = _setup(5, 1, seed=11, solver=solver)
    b = NMPC(a.cfg, path, wf.obstacles, pred, wf.Ts)
    b._compiled_solver = lambda: None  # type: ignore[method-assign]
    q, dq = np.radians(wf.simulate.q0_deg), np.zeros(4)
    for k in range(20):
        ra = a.step(k * wf.Ts, q, dq)
        rb = b.step(k * wf.Ts, q, dq)
        assert ra.status == rb.status and ra.solver_status == rb.solver_status
        assert ra.cost == pytest.approx(rb.cost, rel=1e-7, abs=1e-12)
        assert ra.q_pred is not None and rb.q_pred is not None
        np.testing.assert_allclose(ra.q_pred, rb.q_pred, atol=1e-4)
        # the next state from the model's own prediction (a plant that is the model)
        q, dq = ra.q_pred[0], (ra.q_pred[0] - q) / wf.Ts
