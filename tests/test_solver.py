"""The dedicated SQP reaches the same optimum as scipy's SLSQP (KKT checked); a convex
quadratic with a known optimum; the QP solver against scipy on random convex QPs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import LinearConstraint, minimize

from nmpc.controller.cost import CostEval
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.controller.predictors import LinearToyPredictor
from nmpc.controller.solver import solve_qp, solve_rti, solve_slsqp, solve_sqp
from nmpc.workflows.schema import ControllerConfig, builtin_workflow


def test_qp_active_set_vs_scipy(rng: np.random.Generator) -> None:
    for _ in range(20):
        n, m = 5, 12
        L = rng.normal(size=(n, n))
        H = L @ L.T + 0.1 * np.eye(n)
        c = rng.normal(size=n) * 5
        A = rng.normal(size=(m, n))
        x0 = rng.normal(size=n) * 0.1
        b = A @ x0 + rng.uniform(0.0, 1.0, m)  # x0 feasible
        x, lam, ok = solve_qp(H, c, A, b, x0)
        ref = minimize(
            lambda z: 0.5 * z @ H @ z + c @ z,
            x0,
            jac=lambda z: H @ z + c,
            method="SLSQP",
            constraints=[{"type": "ineq", "fun": lambda z: b - A @ z, "jac": lambda z: -A}],
            options={"ftol": 1e-14, "maxiter": 500},
        )
        assert ok
        assert np.all(A @ x <= b + 1e-9) and np.all(lam >= 0)
        assert np.allclose(x, ref.x, atol=1e-5)
        assert np.allclose(H @ x + c + A.T @ lam, 0.0, atol=1e-8)  # KKT stationarity


class _MLP:
    """Small random-weight numpy MLP predictor (tanh), Jacobians by forward mode."""

    def __init__(self, Ts: float, rng: np.random.Generator):
        self.Ts = Ts
        self.W1 = rng.normal(0, 0.3, (16, 12))
        self.b1 = rng.normal(0, 0.1, 16)
        self.W2 = rng.normal(0, 0.02, (4, 16))
        self.B = np.diag(rng.uniform(0.01, 0.03, 4))

    def _f(self, q, dq, V):
        x = np.concatenate([q, dq, V])
        h = np.tanh(self.W1 @ x + self.b1)
        dq_n = 0.5 * dq + self.B @ V * 10 + self.W2 @ h
        Jx = self.W2 @ ((1 - h**2)[:, None] * self.W1)  # d dq_n / d [q, dq, V]
        Jx[:, 4:8] += 0.5 * np.eye(4)
        Jx[:, 8:] += self.B * 10
        return q + self.Ts * dq_n, dq_n, Jx

    def rollout(self, q0, dq0, V):
        return self.rollout_jac(q0, dq0, V)[:2]

    def rollout_jac(self, q0, dq0, V):
        n = V.shape[0]
        q, dq = np.array(q0, float), np.array(dq0, float)
        Sq, Sd = np.zeros((4, n, 4)), np.zeros((4, n, 4))
        Q, D, dQ, dD = (
            np.zeros((n, 4)),
            np.zeros((n, 4)),
            np.zeros((n, 4, n, 4)),
            np.zeros((n, 4, n, 4)),
        )
        for j in range(n):
            qn, dqn, J = self._f(q, dq, V[j])
            Sd_n = np.einsum("ik,klm->ilm", J[:, :4], Sq) + np.einsum("ik,klm->ilm", J[:, 4:8], Sd)
            Sd_n[:, j, :] += J[:, 8:]
            Sq = Sq + self.Ts * Sd_n
            Sd = Sd_n
            q, dq = qn, dqn
            Q[j], D[j], dQ[j], dD[j] = q, dq, Sq, Sd
        return Q, D, dQ, dD


def _problem(pred, cfg, q0, dq0, t0=0.0):
    wf = builtin_workflow("paper")
    path = PolylinePath.from_config(wf.path)
    ctrl = NMPC(cfg, path, wf.obstacles, pred, pred.Ts)
    ref = path.reference(t0 + pred.Ts * np.arange(1, cfg.Np + 1))

    def evaluate(u, jac):
        V = ctrl.expand(u)
        if jac:
            q, dq, dQ, dD = pred.rollout_jac(q0, dq0, V)
            return ctrl.cost.evaluate(q, dq, ref, ctrl._map_jac(dQ), ctrl._map_jac(dD))
        return ctrl.cost.evaluate(*pred.rollout(q0, dq0, V), ref)

    return evaluate, ctrl.lb, ctrl.ub


def _kkt_residual(evaluate, res, lb, ub) -> float:
    """Stationarity residual at ``res.u`` with least-squares multipliers of the active rows."""
    ev = evaluate(res.u, True)
    n = res.u.size
    act = np.flatnonzero(ev.g <= 1e-7)
    rows = [ev.jac_g[act]]
    at_lb, at_ub = np.flatnonzero(res.u <= lb + 1e-9), np.flatnonzero(res.u >= ub - 1e-9)
    rows += [np.eye(n)[at_lb], -np.eye(n)[at_ub]]
    N = np.concatenate(rows)
    if N.shape[0] == 0:
        return float(np.abs(ev.grad).max())
    lam = np.linalg.lstsq(N.T, ev.grad, rcond=None)[0]
    assert np.all(lam >= -1e-6)
    return float(np.abs(ev.grad - N.T @ lam).max())


def _check_same_optimum(evaluate, lb, ub, u0):
    """Both solvers from ``u0``; each one's optimum is reproduced (or improved) by the
    other. The random problems are multimodal: from the same start the two methods may
    end in different local minima, so the value from the common start is not compared."""
    # tol = 1e-12 on a flat cost: the SQP may need ~110 iterations (linear tail)
    a = solve_sqp(evaluate, u0, lb, ub, max_iter=200, tol=1e-12)
    b = solve_slsqp(evaluate, u0, lb, ub, max_iter=300, tol=1e-14)
    assert a.max_violation <= 1e-8 and b.max_violation <= 1e-6
    assert _kkt_residual(evaluate, a, lb, ub) <= 2e-5
    scale = abs(b.f) + 1e-3
    a2 = solve_sqp(
        evaluate, b.u, lb, ub, max_iter=100, tol=1e-12
    )  # SQP reaches SLSQP's optimum ...
    assert a2.f <= b.f + 1e-6 * scale and a2.max_violation <= 1e-8
    b2 = solve_slsqp(
        evaluate, a.u, lb, ub, max_iter=300, tol=1e-14
    )  # ... and SLSQP cannot improve SQP's
    assert b2.f >= a.f - 1e-6 * (abs(a.f) + 1e-3)
    return a, b2


@pytest.mark.parametrize("Nc", [1, 2])
def test_sqp_matches_slsqp_linear_toy(Nc: int, rng: np.random.Generator) -> None:
    wf = builtin_workflow("paper")
    q_start = np.radians(wf.simulate.q0_deg)
    for _ in range(4):
        cfg = ControllerConfig(Np=5, Nc=Nc, Q=1.0, R=0.2)
        pred = LinearToyPredictor(
            0.5, gain=rng.uniform(0.2, 0.35, 4), tau=rng.uniform(0.02, 0.1, 4)
        )
        q0 = q_start + rng.normal(0, 0.05, 4)
        evaluate, lb, ub = _problem(pred, cfg, q0, rng.normal(0, 0.1, 4), t0=rng.uniform(0, 3))
        a, b = _check_same_optimum(evaluate, lb, ub, rng.uniform(-1, 1, 4 * Nc))
        if abs(a.f - b.f) <= 1e-9 * (abs(a.f) + 1e-3):
            assert np.allclose(a.u, b.u, atol=5e-2)


def test_sqp_matches_slsqp_random_mlp(rng: np.random.Generator) -> None:
    wf = builtin_workflow("paper")
    q_start = np.radians(wf.simulate.q0_deg)
    for _ in range(4):
        cfg = ControllerConfig(Np=5, Nc=1, Q=1.0, R=0.2)
        pred = _MLP(0.5, rng)
        evaluate, lb, ub = _problem(
            pred, cfg, q_start + rng.normal(0, 0.05, 4), np.zeros(4), t0=rng.uniform(0, 3)
        )
        _check_same_optimum(evaluate, lb, ub, np.zeros(4))


class _QuadEval:
    """``f = ½ uᵀPu + qᵀu`` with linear ``g = C u + d`` in the ``CostEval`` interface."""

    def __init__(self, P, q, C, d):
        self.P, self.q, self.C, self.d = P, q, C, d

    def __call__(self, u, jac):
        ev = CostEval(
            f=float(0.5 * u @ self.P @ u + self.q @ u),
            g=self.C @ u + self.d,
            D_P=np.zeros(1),
            D_O=np.zeros(1),
        )
        if jac:
            ev.grad, ev.hess, ev.jac_g = self.P @ u + self.q, self.P.copy(), self.C.copy()
        return ev


def test_sqp_convex_quadratic_known_optimum(rng: np.random.Generator) -> None:
    for n, m in [(4, 30), (8, 60)]:
        for _ in range(5):
            L = rng.normal(size=(n, n))
            P = L @ L.T + 0.1 * np.eye(n)
            q = rng.normal(size=n) * 20
            C = rng.normal(size=(m, n))
            d = rng.uniform(0.5, 3.0, m)  # u = 0 strictly feasible
            lb, ub = np.full(n, -2.0), np.full(n, 2.0)
            f = _QuadEval(P, q, C, d)
            ref = minimize(
                lambda u: 0.5 * u @ P @ u + q @ u,
                np.zeros(n),
                jac=lambda u: P @ u + q,
                hess=lambda u: P,
                method="trust-constr",
                bounds=list(zip(lb, ub, strict=True)),
                constraints=[LinearConstraint(C, -d, np.inf)],
                options={"gtol": 1e-12, "xtol": 1e-14, "maxiter": 5000},
            )
            res = solve_sqp(f, rng.uniform(-1, 1, n), lb, ub, max_iter=20, tol=1e-12)
            assert (
                res.converged and res.iterations <= 4
            )  # exact Hessian: one QP step, then the check
            assert res.max_violation <= 1e-8
            assert res.f <= ref.fun + 1e-7 * (1 + abs(ref.fun))
            assert np.allclose(
                res.u, ref.x, atol=1e-3
            )  # the interior-point reference is the looser one
            assert _kkt_residual(f, res, lb, ub) <= 1e-8


def test_rti_one_iteration_solves_a_convex_quadratic(rng: np.random.Generator) -> None:
    """On a quadratic cost with linear constraints the Gauss-Newton model is exact, so one
    real-time iteration from any start lands on the SQP's optimum."""
    n, m = 8, 60
    for _ in range(5):
        L = rng.normal(size=(n, n))
        P = L @ L.T + 0.1 * np.eye(n)
        f = _QuadEval(P, rng.normal(size=n) * 20, rng.normal(size=(m, n)), rng.uniform(0.5, 3, m))
        lb, ub = np.full(n, -2.0), np.full(n, 2.0)
        ref = solve_sqp(f, np.zeros(n), lb, ub, max_iter=20, tol=1e-12)
        res = solve_rti(f, rng.uniform(-1, 1, n), lb, ub)
        assert res.status == "rti" and res.iterations == 1 and not res.converged
        assert res.max_violation <= 1e-8
        np.testing.assert_allclose(res.u, ref.u, atol=1e-7)
        assert res.f == pytest.approx(ref.f, rel=1e-9, abs=1e-9)


def test_repeated_rti_descends_and_keeps_the_sqp_optimum(rng: np.random.Generator) -> None:
    """Real-time iterations repeated at one state (an SQP without its learnt curvature) lower
    the cost at every iteration while staying feasible, and started at the dedicated SQP's
    optimum they stay there (its first-order conditions hold for the Gauss-Newton QP too)."""
    wf = builtin_workflow("paper")
    q_start = np.radians(wf.simulate.q0_deg)
    for _ in range(3):
        cfg = ControllerConfig(Np=5, Nc=2, Q=1.0, R=0.2)
        pred = LinearToyPredictor(
            0.5, gain=rng.uniform(0.2, 0.35, 4), tau=rng.uniform(0.02, 0.1, 4)
        )
        evaluate, lb, ub = _problem(pred, cfg, q_start + rng.normal(0, 0.05, 4), np.zeros(4), 1.0)
        ref = solve_sqp(evaluate, np.zeros(8), lb, ub, max_iter=200, tol=1e-12)
        assert ref.converged
        u, f_prev = np.zeros(8), evaluate(np.zeros(8), False).f
        for _ in range(15):
            res = solve_rti(evaluate, u, lb, ub)
            assert res.max_violation <= 1e-8 and res.f <= f_prev + 1e-12
            u, f_prev = res.u, res.f
        assert f_prev < evaluate(np.zeros(8), False).f
        at_opt = solve_rti(evaluate, ref.u, lb, ub)
        np.testing.assert_allclose(at_opt.u, ref.u, atol=1e-5)
        assert at_opt.f == pytest.approx(ref.f, rel=1e-9)


def test_rti_qp_failure_and_non_finite_are_reported() -> None:
    # x1 <= -1 and x1 >= 0 cannot both hold: the elastic QP gives the least violation, and
    # the result reports what is left of it
    f = _QuadEval(
        np.eye(2), np.zeros(2), np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, 0.0])
    )
    res = solve_rti(f, np.zeros(2), np.full(2, -5.0), np.full(2, 5.0))
    assert res.status in ("rti", "line_search", "qp_failed") and res.max_violation > 0.1
    assert not res.converged

    class _NaN(_QuadEval):
        def __call__(self, u, jac):
            ev = super().__call__(u, jac)
            ev.f = float("nan")
            return ev

    bad = _NaN(np.eye(2), np.zeros(2), np.zeros((1, 2)), np.ones(1))
    assert solve_rti(bad, np.zeros(2), np.full(2, -1.0), np.full(2, 1.0)).status == "non_finite"


def test_qp_dual_detects_infeasible_and_elastic_sqp_recovers() -> None:
    H, c = np.eye(2), np.zeros(2)
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    x, lam, ok = solve_qp(H, c, A, np.array([-1.0, 0.0]), np.zeros(2))  # x1 <= -1 and x1 >= 0
    assert not ok
    # min ½|u|² + u2 s.t. u1 >= 1, from an infeasible start
    f = _QuadEval(np.eye(2), np.array([0.0, 1.0]), np.array([[1.0, 0.0]]), np.array([-1.0]))
    res = solve_sqp(f, np.array([-3.0, 0.0]), np.full(2, -5.0), np.full(2, 5.0), tol=1e-12)
    assert res.converged and res.max_violation <= 1e-8
    assert np.allclose(res.u, [1.0, -1.0], atol=1e-8)


def test_mlp_jacobian_is_right(rng: np.random.Generator) -> None:
    pred = _MLP(0.5, rng)
    V = rng.normal(0, 3, (4, 4))
    q0, dq0 = rng.normal(size=4), rng.normal(size=4)
    _, _, dQ, dD = pred.rollout_jac(q0, dq0, V)
    h = 1e-6
    for l in range(4):
        for m in range(4):
            E = np.zeros_like(V)
            E[l, m] = h
            qp, dp = pred.rollout(q0, dq0, V + E)
            qm, dm = pred.rollout(q0, dq0, V - E)
            assert np.allclose(dQ[:, :, l, m], (qp - qm) / (2 * h), atol=1e-7)
            assert np.allclose(dD[:, :, l, m], (dp - dm) / (2 * h), atol=1e-7)


def test_sqp_hessian_hook_replaces_the_hessian_model() -> None:
    """``solve_sqp(hessian=)``: the QP's Hessian comes from the hook (given the point, the
    evaluation's Hessian and the last multipliers). On a quadratic whose evaluation reports
    a poor Hessian (the identity), the exact one from the hook solves it in one step, to
    the closed-form minimiser; the solver's own model needs more iterations."""
    rng = np.random.default_rng(3)
    M = rng.normal(size=(6, 6))
    Q = M @ M.T + 0.1 * np.eye(6)
    c = rng.normal(size=6)

    def evaluate(u: np.ndarray, jac: bool) -> CostEval:
        d = u - c
        ev = CostEval(f=0.5 * float(d @ Q @ d), g=np.zeros(0), D_P=np.zeros(1), D_O=np.zeros(1))
        if jac:
            ev.grad, ev.hess, ev.jac_g = Q @ d, np.eye(6), np.zeros((0, 6))
        return ev

    seen = []

    def exact(u: np.ndarray, H: np.ndarray, lam: np.ndarray) -> np.ndarray:
        seen.append((H.copy(), lam.size))
        return Q

    lb, ub = np.full(6, -100.0), np.full(6, 100.0)
    r = solve_sqp(evaluate, np.zeros(6), lb, ub, max_iter=50, kkt_tol=1e-9, hessian=exact)
    assert r.converged and r.iterations <= 2
    np.testing.assert_allclose(r.u, c, atol=1e-9)
    assert all(np.array_equal(H, np.eye(6)) and n == 0 for H, n in seen)
    own = solve_sqp(evaluate, np.zeros(6), lb, ub, max_iter=50, kkt_tol=1e-9)
    assert own.iterations > r.iterations
