"""Solvers for the NMPC's small nonlinear program

    min_u f(u)   s.t.   g(u) >= 0,   lb <= u <= ub

where ``evaluate(u, jac)`` returns a :class:`~nmpc.controller.cost.CostEval`
(``f``, ``g`` and, with ``jac``, ``grad``, a positive-semidefinite ``hess`` and
``jac_g``).

* :func:`solve_sqp` — the dedicated SQP: Gauss-Newton Hessian (plus a small
  Levenberg term), an elastic QP subproblem (one shared slack keeps it always
  feasible) solved by :func:`solve_qp`, a primal active-set method, and a
  backtracking line search on the l1 merit function ``f + rho * sum(max(0, -g))``.
* :func:`solve_slsqp` — the reference: scipy's SLSQP on the same functions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from nmpc.controller.cost import CostEval

__all__ = ["SolveResult", "solve_qp", "solve_sqp", "solve_slsqp"]

Evaluate = Callable[[np.ndarray, bool], CostEval]


@dataclass
class SolveResult:
    """Outcome of a solve: ``u``, cost ``f``, its evaluation ``ev`` at ``u``, ``status``
    (``"converged"``, ``"max_iter"``, ``"line_search"``, ``"qp_failed"``, ``"non_finite"``
    or scipy's message), ``iterations``, ``converged`` and ``max_violation`` of g >= 0."""

    u: np.ndarray
    f: float
    ev: CostEval
    status: str
    iterations: int
    converged: bool
    max_violation: float


def solve_qp(
    H: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray, x0: np.ndarray, max_iter: int = 200, tol: float = 1e-12
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Strictly convex QP ``min ½ xᵀHx + cᵀx  s.t.  A x <= b`` from a feasible ``x0``.

    Primal active-set method (blocking constraints enter by the ratio test, the one
    with the most negative multiplier leaves). Returns ``x``, multipliers ``lam``
    (m,) (>= 0, zero off the active set) and whether it finished within ``max_iter``.
    """
    n, m = H.shape[0], A.shape[0]
    x = x0.astype(float).copy()
    W: list[int] = []
    lam = np.zeros(m)
    K = np.zeros((n + m, n + m))
    rhs = np.zeros(n + m)
    at_opt = False  # x minimises the QP on the current working set (after a full step)
    for _ in range(max_iter):
        k = len(W)
        K[:n, :n] = H
        if k:
            Aw = A[W]
            K[:n, n : n + k] = Aw.T
            K[n : n + k, :n] = Aw
            K[n : n + k, n : n + k] = 0.0
        rhs[:n] = -(H @ x + c)
        rhs[n : n + k] = 0.0
        sol = np.linalg.solve(K[: n + k, : n + k], rhs[: n + k])
        d, lw = sol[:n], sol[n : n + k]
        if at_opt or np.max(np.abs(d)) <= 1e-12 * (1.0 + np.max(np.abs(x))):
            at_opt = False
            if k == 0 or lw.min() >= -tol:
                lam[:] = 0.0
                lam[W] = np.maximum(lw, 0.0) if k else lam[W]
                return x, lam, True
            W.pop(int(np.argmin(lw)))
            continue
        Ad = A @ d
        slack = b - A @ x
        cand = Ad > 1e-14
        if W:
            cand[W] = False
        alpha, block = 1.0, -1
        if np.any(cand):
            ratios = np.where(cand, np.maximum(slack, 0.0) / np.where(cand, Ad, 1.0), np.inf)
            i = int(np.argmin(ratios))
            if ratios[i] < 1.0:
                alpha, block = float(ratios[i]), i
        x += alpha * d
        if block >= 0:
            W.append(block)
        else:
            at_opt = True
    return x, lam, False


def _viol(g: np.ndarray) -> float:
    return float(np.sum(np.maximum(-g, 0.0)))


def solve_sqp(
    evaluate: Evaluate,
    u0: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    max_iter: int = 50,
    tol: float = 1e-8,
    elastic_weight: float = 1e3,
) -> SolveResult:
    """Dedicated SQP from ``u0`` (clipped to the bounds). ``tol`` bounds the change of
    the merit function and the step (relative to 1 + |u|) at convergence."""
    u = np.clip(np.asarray(u0, dtype=float), lb, ub)
    n = u.size
    ev = evaluate(u, True)
    if not (np.isfinite(ev.f) and np.all(np.isfinite(ev.g)) and np.all(np.isfinite(ev.grad))):
        return SolveResult(u, ev.f, ev, "non_finite", 0, False, np.inf)
    rho = 1.0
    lm = 1e-6  # Levenberg-Marquardt damping, relative to the largest curvature
    status, it, converged = "max_iter", 0, False
    ng = ev.g.size
    # elastic QP in x = (p, t): box rows, linearised g rows, t >= 0
    A = np.zeros((2 * n + ng + 1, n + 1))
    A[:n, :n] = np.eye(n)
    A[n : 2 * n, :n] = -np.eye(n)
    A[2 * n : 2 * n + ng, n] = -1.0
    A[-1, n] = -1.0
    b = np.zeros(2 * n + ng + 1)
    Hx = np.zeros((n + 1, n + 1))
    cx = np.zeros(n + 1)
    for it in range(1, max_iter + 1):
        H = ev.hess
        mu = lm * (float(np.max(np.diag(H))) + 1e-12)
        Hx[:n, :n] = H + mu * np.eye(n)
        Hx[n, n] = 1e-6 * elastic_weight
        cx[:n] = ev.grad
        cx[n] = elastic_weight
        A[2 * n : 2 * n + ng, :n] = -ev.jac_g
        b[:n] = ub - u
        b[n : 2 * n] = u - lb
        b[2 * n : 2 * n + ng] = ev.g
        x0 = np.zeros(n + 1)
        x0[n] = max(0.0, float(np.max(-ev.g))) if ng else 0.0
        x, lam, ok = solve_qp(Hx, cx, A, b, x0)
        p = x[:n]
        if not np.all(np.isfinite(x)):
            status = "qp_failed"
            break
        lam_g = lam[2 * n : 2 * n + ng]
        rho = max(rho, 1.5 * float(lam_g.max(initial=0.0)) + 1e-3)
        v0 = _viol(ev.g)
        phi0 = ev.f + rho * v0
        gp = float(ev.grad @ p)
        pred_decrease = -(gp + 0.5 * float(p @ (H @ p)))  # of f, by the QP model
        D = min(gp - rho * v0, -0.5 * float(p @ (Hx[:n, :n] @ p)))
        if v0 <= 1e-9 and (
            np.max(np.abs(p)) <= tol * (1.0 + np.max(np.abs(u))) or pred_decrease <= tol * (1.0 + abs(ev.f))
        ):
            status, converged = "converged", True
            break
        alpha, accepted = 1.0, False
        for _ in range(12):
            un = np.clip(u + alpha * p, lb, ub)
            evn = evaluate(un, False)
            if np.isfinite(evn.f) and np.all(np.isfinite(evn.g)):
                phin = evn.f + rho * _viol(evn.g)
                if phin <= phi0 + 1e-4 * alpha * D:
                    accepted = True
                    break
            alpha *= 0.5
        if accepted:
            # trust-region style damping from the ratio of actual to predicted decrease
            ratio = (ev.f - evn.f) / max(alpha * pred_decrease, 1e-300)
            lm = min(lm * 10.0, 1e3) if (alpha < 1.0 or ratio < 0.25) else (max(lm / 3.0, 1e-9) if ratio > 0.75 else lm)
        if not accepted:
            status = "line_search"
            converged = bool(_viol(ev.g) <= 1e-9 and np.max(np.abs(p)) <= 1e-4 * (1.0 + np.max(np.abs(u))))
            break
        u = un
        ev = evaluate(u, True)
        if not (np.isfinite(ev.f) and np.all(np.isfinite(ev.g)) and np.all(np.isfinite(ev.grad))):
            return SolveResult(u, ev.f, ev, "non_finite", it, False, np.inf)
    return SolveResult(u, float(ev.f), ev, status, it, converged, float(np.max(-ev.g, initial=0.0)))


def solve_slsqp(
    evaluate: Evaluate, u0: np.ndarray, lb: np.ndarray, ub: np.ndarray, max_iter: int = 50, tol: float = 1e-8
) -> SolveResult:
    """scipy SLSQP reference on the same problem (exact gradients, no Hessian)."""
    cache: dict[bytes, CostEval] = {}

    def ev_at(u: np.ndarray) -> CostEval:
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = evaluate(u.copy(), True)
        return cache[key]

    cons = [{"type": "ineq", "fun": lambda u: ev_at(u).g, "jac": lambda u: ev_at(u).jac_g}]
    u0 = np.clip(np.asarray(u0, dtype=float), lb, ub)
    res = minimize(
        lambda u: (ev_at(u).f, ev_at(u).grad),
        u0,
        jac=True,
        method="SLSQP",
        bounds=list(zip(lb, ub)),
        constraints=cons,
        options={"maxiter": max_iter, "ftol": tol},
    )
    u = np.clip(res.x, lb, ub)
    ev = evaluate(u, True)
    return SolveResult(
        u, float(ev.f), ev, "converged" if res.success else str(res.message), int(res.nit), bool(res.success),
        float(np.max(-ev.g, initial=0.0)),
    )
