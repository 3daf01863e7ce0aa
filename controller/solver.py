"""Solvers for the NMPC's small nonlinear program

    min_u f(u)   s.t.   g(u) >= 0,   lb <= u <= ub

where ``evaluate(u, jac)`` returns a :class:`~nmpc.controller.cost.CostEval`
(``f``, ``g`` and, with ``jac``, ``grad``, a positive-semidefinite ``hess`` and
``jac_g``).

* :func:`solve_sqp` — the dedicated SQP. Hessian model: the Gauss-Newton ``hess``
  of the cost plus a structured symmetric-rank-one correction learnt from the
  secant of the Lagrangian gradient (it supplies what Gauss-Newton leaves out: the
  curvature of the predictor, the kinematics and the constraints, which matters in
  the flat redundant direction of the arm), made positive definite by an eigenvalue
  floor. With ``[controller] sqp_hessian = "exact"`` the evaluation's ``hess`` is the
  cost's exact Hessian instead (:meth:`NmpcCost.exact_hessian
  <nmpc.controller.cost.NmpcCost.exact_hessian>`, the nets' rollout curvature by an
  adjoint pass) and the SQP runs with ``secant = False`` (no SR1 correction; negative
  eigenvalues reflected, then floored). QP subproblem: :func:`_qp_dual` (Goldfarb-Idnani dual active set); the
  working set of the previous iteration is tried first (one KKT solve); an
  infeasible linearisation falls back to an elastic QP (one shared slack).
  Globalisation: Armijo backtracking (safeguarded quadratic interpolation) on the
  l1 merit ``f + rho * sum(max(0, -g))``, with a second-order correction when a
  full step is rejected because the constraint violation grew. Trial points are
  evaluated without Jacobians, except a full step right after an accepted full
  step (then it usually becomes the next iterate).
* :func:`solve_rti` — a real-time iteration (after acados' SQP-RTI): one iteration of
  :func:`solve_sqp` per control step from the warm start (the previous solution
  shifted), Gauss-Newton Hessian with its eigenvalues floored at ``hess_floor`` (1e-4)
  of the largest (damping along the arm's redundancy); the full step is taken when the
  merit accepts it
  (acados takes it always: here a full step from a cold start can oscillate on cost
  eq. 10) and backtracked otherwise. One evaluation with derivatives per control step,
  all of it after the measurement.
* :class:`RtiPhases` (:func:`compiled_rti`) — the same iteration split into acados'
  two phases: with single shooting the linearisation depends on the initial state, so
  the preparation (before the measurement) linearises at the model's prediction of it,
  with the derivatives w.r.t. the initial state too, and the feedback corrects that QP to
  first order for the measured state and solves it once (full step). What the NMPC runs
  for ``solver = "rti"`` with ``rti_prepare = true``.
* :func:`solve_slsqp` — the reference: scipy's SLSQP on the same functions.
* :func:`compiled_sqp` — :func:`solve_sqp` and :func:`solve_rti` compiled in one call
  around the fused evaluation (:mod:`nmpc.controller._solver_kernels`; same decisions to
  rounding), what the NMPC runs for ``solver = "sqp"`` / ``"rti"`` when the compiled
  evaluation is available.

Convergence of :func:`solve_sqp`: feasible (violation <= 1e-9) and the QP model's
decrease ``-(grad·p + ½ pᵀBp)`` <= ``tol * (1 + |f|)`` or ``max|p| <= tol * (1 + max|u|)``;
with ``kkt_tol`` instead a KKT test: feasible and the stationarity residual at ``u`` with
the QP's multipliers, ``‖grad - Aᵀλ‖∞ = ‖B p‖∞`` <= ``kkt_tol`` (the test CasADi's
sqpmethod and acados apply; used by ``benchmarks/nmpc_solver.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from nmpc.controller import fastpred
from nmpc.controller.cost import CostEval, NmpcCost
from nmpc.controller.predictors import Predictor

__all__ = [
    "RtiPhases",
    "SolveResult",
    "compiled_rti",
    "compiled_sqp",
    "solve_qp",
    "solve_rti",
    "solve_sqp",
    "solve_slsqp",
]

Evaluate = Callable[[np.ndarray, bool], CostEval]


@dataclass
class SolveResult:
    """Outcome of a solve: ``u``, cost ``f``, its evaluation ``ev`` at ``u``, ``status``
    (``"converged"``, ``"max_iter"``, ``"line_search"``, ``"qp_failed"``, ``"non_finite"``,
    ``"rti"`` (one real-time iteration) or scipy's message), ``iterations``, ``converged`` and ``max_violation`` of g >= 0."""

    u: np.ndarray
    f: float
    ev: CostEval
    status: str
    iterations: int
    converged: bool
    max_violation: float


# -- QP ---------------------------------------------------------------------------
QP_OK, QP_INFEASIBLE, QP_MAX_ITER = 0, 1, 2


def _qp_dual(T: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray, max_iter: int = 200):
    """Goldfarb-Idnani dual active-set method for ``min ½ xᵀGx + cᵀx  s.t.  A x >= b``.

    ``T`` (n, n) is any matrix with ``Tᵀ G T = I`` (``x = T y`` turns the Hessian into
    the identity). Rows are normalised in the ``y`` space; the active normals are kept
    as an orthonormal basis ``Q`` (Gram-Schmidt with re-orthogonalisation) and the
    inverse of their triangular factor. Returns ``x``, multipliers ``lam`` (m,) (>= 0)
    or None, and a status: ``QP_OK``, ``QP_INFEASIBLE`` or ``QP_MAX_ITER``.
    """
    n, m = c.size, b.size
    Ah = A @ T
    nrm = np.sqrt(np.einsum("ij,ij->i", Ah, Ah))
    nrm[nrm < 1e-300] = 1.0
    inv = 1.0 / nrm
    Ah *= inv[:, None]
    bh = b * inv
    y = -(T.T @ c)
    Q = np.zeros((n, n))
    Ri = np.zeros((n, n))  # inverse of the upper-triangular factor of the active normals
    act: list[int] = []
    ua: list[float] = []
    k = it = 0
    s = Ah @ y
    s -= bh
    while True:
        if k:
            s[act] = 0.0
        p = int(np.argmin(s))
        if s[p] >= -1e-12 * (1.0 + abs(bh[p])):
            break
        w = Ah[p]
        sp, up = float(s[p]), 0.0
        while True:
            it += 1
            if it > max_iter:
                return T @ y, None, QP_MAX_ITER
            if k:
                Qk = Q[:, :k]
                w1 = Qk.T @ w
                z = w - Qk @ w1
                c2 = Qk.T @ z
                z -= Qk @ c2
                w1 += c2
                rv = Ri[:k, :k] @ w1
                r = rv.tolist()
            else:
                z, r = w, []
            zz = float(z @ z)
            t2 = -sp / zz if zz > 1e-24 else np.inf  # full step: constraint p becomes active
            t1, drop = np.inf, -1  # partial step: an active multiplier reaches zero
            for j in range(k):
                if r[j] > 1e-14:
                    tj = ua[j] / r[j]
                    if tj < t1:
                        t1, drop = tj, j
            if t1 == np.inf and t2 == np.inf:
                return T @ y, None, QP_INFEASIBLE
            t = t1 if t1 < t2 else t2
            if t2 < np.inf:
                y = y + t * z
                sp += t * zz
            for j in range(k):
                ua[j] -= t * r[j]
            up += t
            if t2 <= t1:
                nz = zz**0.5
                Q[:, k] = z / nz
                if k:
                    Ri[:k, k] = rv * (-1.0 / nz)
                Ri[k, k] = 1.0 / nz
                ua.append(up)
                act.append(p)
                k += 1
                break
            act.pop(drop)
            ua.pop(drop)
            k -= 1
            Q[:] = 0.0
            Ri[:] = 0.0
            if k:
                Qn, Rn = np.linalg.qr(Ah[act].T)
                Q[:, :k] = Qn
                Ri[:k, :k] = np.linalg.inv(Rn)
        s = Ah @ y
        s -= bh
    lam = np.zeros(m)
    if k:
        lam[act] = np.maximum(ua, 0.0) * inv[act]
    return T @ y, lam, QP_OK


def _qp_on_working_set(G: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray, W: np.ndarray):
    """The QP ``min ½ xᵀGx + cᵀx  s.t.  A x >= b`` solved with the rows ``W`` as equalities;
    returned (``x``, ``lam``) only if that is its KKT point (multipliers >= 0, all rows met)."""
    n, k = c.size, W.size
    if k > n:
        return None
    K = np.zeros((n + k, n + k))
    K[:n, :n] = G
    Aw = A[W]
    K[:n, n:] = -Aw.T
    K[n:, :n] = Aw
    rhs = np.empty(n + k)
    rhs[:n] = -c
    rhs[n:] = b[W]
    try:
        sol = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError:
        return None
    x, lw = sol[:n], sol[n:]
    if k and lw.min() < 0.0:
        return None
    if not np.isfinite(sol).all() or (A @ x - b).min() < -1e-10 * (1.0 + np.abs(b).max()):
        return None
    r = G @ x + c - Aw.T @ lw
    if np.abs(r).max() > 1e-9 * (1.0 + np.abs(c).max()):
        return None
    lam = np.zeros(b.size)
    lam[W] = lw
    return x, lam


def _convexify(
    B: np.ndarray, floor: float = 1e-8, reflect: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """``(T, G)``: ``G`` is ``B`` with its eigenvalues raised to ``floor * max eig`` (with
    ``reflect``: their magnitudes, raised to ``floor * max |eig|``) and ``Tᵀ G T = I``."""
    e, V = np.linalg.eigh(0.5 * (B + B.T))
    if reflect:
        e = np.maximum(np.abs(e), floor * max(float(np.abs(e).max()), 1e-300))
    else:
        e = np.maximum(e, floor * max(float(e[-1]), 1e-300))
    return V * (1.0 / np.sqrt(e)), (V * e) @ V.T


def solve_qp(
    H: np.ndarray,
    c: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    x0: np.ndarray,
    max_iter: int = 200,
    tol: float = 1e-12,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Strictly convex QP ``min ½ xᵀHx + cᵀx  s.t.  A x <= b``.

    Solved by the dual active-set method of the SQP (which needs no feasible start:
    ``x0`` is returned when the QP is infeasible or the iteration limit is hit; ``tol``
    is kept for compatibility). Returns ``x``, multipliers ``lam`` (m,) (>= 0, zero off
    the active set; ``H x + c + Aᵀ lam = 0``) and whether it succeeded.
    """
    T, _ = _convexify(np.asarray(H, dtype=float), 0.0)
    x, lam, st = _qp_dual(
        T,
        np.asarray(c, dtype=float),
        -np.asarray(A, dtype=float),
        -np.asarray(b, dtype=float),
        max_iter,
    )
    if st != QP_OK:
        return np.asarray(x0, dtype=float).copy(), np.zeros(len(b)), False
    return x, lam, True


# -- SQP --------------------------------------------------------------------------
def _finite(ev: CostEval, jac: bool) -> bool:
    ok = bool(np.isfinite(ev.f) and np.isfinite(ev.g).all())
    if not (ok and jac):
        return ok
    if ev.grad is None or ev.hess is None or ev.jac_g is None:
        return False
    return bool(
        np.isfinite(ev.grad).all() and np.isfinite(ev.jac_g).all() and np.isfinite(ev.hess).all()
    )


def _viol(g: np.ndarray) -> float:
    return float(np.sum(np.maximum(-g, 0.0)))


def _qp_rows(ng: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The QP's rows ``A p >= b`` for ``ng`` constraints and ``n`` variables: linearised g
    (rows filled per iteration), ``p >= lb - u``, ``-p >= u - ub``; and ``b`` (to fill)."""
    A = np.zeros((ng + 2 * n, n))
    A[ng : ng + n] = np.eye(n)
    A[ng + n :] = -np.eye(n)
    return A, np.empty(ng + 2 * n)


def _qp_step(
    T: np.ndarray,
    G: np.ndarray,
    grad: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    ng: int,
    W: np.ndarray,
    elastic_weight: float,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The SQP's QP: the working set ``W`` first, then the dual active-set method, then the
    elastic QP; ``(p, multipliers)`` or None when all three fail."""
    sol = _qp_on_working_set(G, grad, A, b, W)
    if sol is not None:
        return sol
    p, lam, st = _qp_dual(T, grad, A, b)
    if st != QP_OK:
        p, lam, st = _elastic_qp(T, grad, A, b, ng, elastic_weight)
        if st != QP_OK:
            return None
    return p, lam


def solve_rti(
    evaluate: Evaluate,
    u0: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    max_iter: int = 1,
    tol: float = 1e-8,
    elastic_weight: float = 1e3,
    hess_floor: float = 1e-4,
) -> SolveResult:
    """One real-time iteration from ``u0`` (clipped to the bounds): one iteration of
    :func:`solve_sqp` (Gauss-Newton Hessian: nothing is learnt yet), whose full step is
    taken when the merit accepts it and backtracked otherwise, without the derivatives
    at the new point that a next iteration would need. ``hess_floor``: the Hessian's
    eigenvalues are raised to at least ``hess_floor`` times the largest, a
    Levenberg-Marquardt damping of the directions the Gauss-Newton model leaves flat (the
    arm's redundancy); with the SQP's own 1e-8 the 50 Hz workflow's closed loop
    oscillated into the obstacles within 7 s. ``max_iter`` is accepted for a
    common signature and not used; ``tol`` is :func:`solve_sqp`'s convergence test, and
    ``converged`` is set only when ``u0`` already passes it. ``ev`` is the evaluation
    (without derivatives) at the returned ``u``."""
    del max_iter
    res = solve_sqp(
        evaluate, u0, lb, ub, 1, tol, elastic_weight, final_derivatives=False, hess_floor=hess_floor
    )
    if res.status == "max_iter":
        res.status = "rti"
    return res


def _viol_max(g: np.ndarray) -> float:
    return float(np.max(-g, initial=0.0))


def solve_sqp(
    evaluate: Evaluate,
    u0: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    max_iter: int = 50,
    tol: float = 1e-8,
    elastic_weight: float = 1e3,
    kkt_tol: float | None = None,
    final_derivatives: bool = True,
    hess_floor: float = 1e-8,
    hessian: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
    secant: bool = True,
) -> SolveResult:
    """Dedicated SQP from ``u0`` (clipped to the bounds); ``tol``, ``kkt_tol``: see the module
    docstring; ``hess_floor``: the eigenvalue floor of the QP's Hessian, relative to its
    largest eigenvalue. ``hessian(u, hess_gn, lam_g)``, for studies of the Hessian model
    (``benchmarks/sqp_curvature.py``): the QP's Hessian at ``u`` (before the floor) in
    place of the Gauss-Newton one plus the SR1 correction, given the Gauss-Newton one and
    the constraints' multipliers of the last QP (zeros at the first).
    The returned ``ev`` is the evaluation (with derivatives) at ``u``, the last point
    evaluated; with ``final_derivatives = False`` the last iteration's new point is not
    differentiated (its ``ev`` may lack them). ``secant = False``: no SR1 correction, and the
    QP's Hessian is the evaluation's ``hess`` with its negative eigenvalues reflected
    (their magnitudes) before the floor: for an exact, indefinite ``hess``
    (``[controller] sqp_hessian = "exact"``); a floor alone would make the directions of
    negative curvature flat, and the QP's steps along them huge."""
    lb = np.asarray(lb, dtype=float)
    ub = np.asarray(ub, dtype=float)
    u = np.clip(np.asarray(u0, dtype=float), lb, ub)
    n = u.size
    ev = evaluate(u, True)
    if not _finite(ev, True):
        return SolveResult(u, float(ev.f), ev, "non_finite", 0, False, np.inf)
    ng = ev.g.size
    A, b = _qp_rows(ng, n)
    S = np.zeros((n, n))  # secant correction to the Gauss-Newton Hessian
    lam_g = np.zeros(ng)
    rho = 0.0
    scale_g = 1.0 + float(np.abs(ev.g).max(initial=0.0))
    W = np.flatnonzero(ev.g <= 1e-6 * scale_g)  # guess of the working set: nearly active rows
    full_ok = False
    status, converged, it = "max_iter", False, 0
    for it in range(1, max_iter + 1):
        g = ev.g
        grad, hess, J = ev.derivatives()
        B = hess + S if hessian is None else hessian(u, hess, lam_g)
        T, G = _convexify(B, hess_floor, reflect=not secant)
        A[:ng] = J
        b[:ng] = -g
        b[ng : ng + n] = lb - u
        b[ng + n :] = u - ub
        sol = _qp_step(T, G, grad, A, b, ng, W, elastic_weight)
        if sol is None:
            status = "qp_failed"
            break
        p, lam = sol
        W = np.flatnonzero(lam > 0.0)
        lam_g = lam[:ng]
        v0 = _viol(g)
        gp = float(grad @ p)
        pGp = float(p @ (G @ p))
        model = -(gp + 0.5 * pGp)
        pmax = float(np.max(np.abs(p), initial=0.0))
        if kkt_tol is not None:
            done = v0 <= 1e-9 and float(np.max(np.abs(G @ p), initial=0.0)) <= kkt_tol
        else:
            done = v0 <= 1e-9 and (
                pmax <= tol * (1.0 + float(np.max(np.abs(u)))) or model <= tol * (1.0 + abs(ev.f))
            )
        if done:
            status, converged = "converged", True
            break
        rho = max(rho, 1.1 * float(lam_g.max(initial=0.0)) + 1e-6)
        Jp = J @ p
        vlin = _viol(g + Jp)
        phi0 = ev.f + rho * v0
        D = min(gp + rho * (vlin - v0), -0.5 * pGp)  # directional derivative of the merit (bound)
        un = np.clip(u + p, lb, ub)
        evn = evaluate(un, full_ok)
        phin = evn.f + rho * _viol(evn.g) if _finite(evn, False) else np.inf
        accepted = phin <= phi0 + 1e-4 * D
        if not accepted and np.isfinite(phin) and ng:
            # second-order correction: shift the linearised constraints by their error at u + p
            b2 = b.copy()
            b2[:ng] = -(evn.g - Jp)
            sol2 = _qp_on_working_set(G, grad, A, b2, W)
            p2, st2 = (sol2[0], QP_OK) if sol2 is not None else _qp_dual(T, grad, A, b2)[::2]
            if st2 == QP_OK:
                un2 = np.clip(u + p2, lb, ub)
                ev2 = evaluate(un2, False)
                if _finite(ev2, False) and ev2.f + rho * _viol(ev2.g) <= phi0 + 1e-4 * D:
                    accepted, un, evn = True, un2, ev2
        full_ok = bool(accepted)
        alpha = 1.0
        while not accepted and alpha > 1e-6:
            if np.isfinite(phin):
                den = 2.0 * (phin - phi0 - alpha * D)
                a_new = -D * alpha * alpha / den if den > 0.0 else 0.5 * alpha
                alpha = min(max(a_new, 0.25 * alpha), 0.5 * alpha)
            else:
                alpha *= 0.25
            un = np.clip(u + alpha * p, lb, ub)
            evn = evaluate(un, False)
            phin = evn.f + rho * _viol(evn.g) if _finite(evn, False) else np.inf
            accepted = phin <= phi0 + 1e-4 * alpha * D
        if not accepted:
            status = "line_search"
            converged = kkt_tol is None and bool(
                v0 <= 1e-9 and model <= 1e3 * tol * (1.0 + abs(ev.f))
            )
            break
        if it == max_iter and not final_derivatives:
            u, ev = un, evn
            break
        if evn.grad is None:
            evn = evaluate(un, True)
        if not _finite(evn, True):
            return SolveResult(un, float(evn.f), evn, "non_finite", it, False, np.inf)
        if not secant:
            u, ev = un, evn
            continue
        # structured SR1 update of the correction: B s = y on the Lagrangian's gradient
        s = un - u
        grad_n, hess_n, J_n = evn.derivatives()
        y = (grad_n - grad) - (J_n - J).T @ lam_g
        r = y - hess_n @ s - S @ s
        den = float(r @ s)
        if abs(den) > 1e-8 * float(np.linalg.norm(r) * np.linalg.norm(s)) and den != 0.0:
            S += np.outer(r, r) / den
        u, ev = un, evn
    return SolveResult(u, float(ev.f), ev, status, it, converged, _viol_max(ev.g))


def _elastic_qp(T: np.ndarray, c: np.ndarray, A: np.ndarray, b: np.ndarray, ng: int, weight: float):
    """The QP with one shared slack ``t >= 0`` on the ``ng`` linearised rows, cost
    ``+ weight * t + ½ 1e-6 weight t²`` (always feasible): step and multipliers of the rows."""
    n, m = c.size, b.size
    Ae = np.zeros((m + 1, n + 1))
    Ae[:m, :n] = A
    Ae[:ng, n] = 1.0
    Ae[m, n] = 1.0
    be = np.zeros(m + 1)
    be[:m] = b
    Te = np.zeros((n + 1, n + 1))
    Te[:n, :n] = T
    Te[n, n] = 1.0 / np.sqrt(1e-6 * weight)
    ce = np.zeros(n + 1)
    ce[:n] = c
    ce[n] = weight
    x, lam, st = _qp_dual(Te, ce, Ae, be)
    if st != QP_OK:
        return None, None, st
    return x[:n], lam[:m], st


def solve_slsqp(
    evaluate: Evaluate,
    u0: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    max_iter: int = 50,
    tol: float = 1e-8,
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
        bounds=list(zip(lb, ub, strict=True)),
        constraints=cons,
        options={"maxiter": max_iter, "ftol": tol},
    )
    u = np.clip(res.x, lb, ub)
    ev = evaluate(u, True)
    return SolveResult(
        u,
        float(ev.f),
        ev,
        "converged" if res.success else str(res.message),
        int(res.nit),
        bool(res.success),
        float(np.max(-ev.g, initial=0.0)),
    )


# -- compiled ----------------------------------------------------------------------
_STATUS = ("converged", "max_iter", "line_search", "qp_failed", "non_finite")


def compiled_sqp(cost: NmpcCost, predictor: Predictor, Nc: int):
    """:func:`solve_sqp` (and, with ``rti = True``, :func:`solve_rti`) compiled in one call
    around the fused evaluation of ``cost`` for ``predictor``
    (:mod:`nmpc.controller._solver_kernels`), or None where the fused evaluation is not
    available (:meth:`NmpcCost.kernel_setup <nmpc.controller.cost.NmpcCost.kernel_setup>`).

    Returns ``solve(q0, dq0, ref, u0, lb, ub, q_ref=None, *, max_iter=50, tol=1e-8,
    elastic_weight=1e3, kkt_tol=None, rti=False, hess_floor=1e-8) -> (SolveResult, q, dq)``:
    the same problem as ``solve_sqp(evaluate, u0, lb, ub, ...)`` on the fused evaluation of
    the measurement ``q0``, ``dq0`` and references ``ref`` (Np, 3) (``q_ref`` (Np, 4): the
    planned postures), with the predicted ``q``, ``dq`` (Np, 4) at the returned ``u``. The
    predictor's current weights and the cost's current margins are read at every call."""
    setup = cost.kernel_setup(predictor)
    if setup is None:  # not a one-hidden-layer FastPredictor, or numba unavailable
        return None
    from nmpc.controller import _solver_kernels as sk

    k, cst, geo = setup
    assert isinstance(predictor, fastpred.FastPredictor)  # kernel_setup checked it
    Nc = int(Nc)
    nu = 4 * Nc
    M = len(cost.obstacles)
    bufs: dict[tuple[int, int, int], tuple] = {}
    contig = np.ascontiguousarray

    def solve(
        q0: np.ndarray,
        dq0: np.ndarray,
        ref: np.ndarray,
        u0: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
        q_ref: np.ndarray | None = None,
        *,
        max_iter: int = 50,
        tol: float = 1e-8,
        elastic_weight: float = 1e3,
        kkt_tol: float | None = None,
        rti: bool = False,
        hess_floor: float = 1e-8,
    ) -> tuple[SolveResult, np.ndarray, np.ndarray]:
        if q_ref is not None and cst[11] > 0.0:  # the kernel reads the plan from ref[:, 3:7]
            ref = np.concatenate([ref, q_ref], axis=1)
        kp = predictor.kernel_params
        assert kp is not None  # set_params keeps the kernels' shape
        waT, wa, wo, bo, A, B, mode, _, wl = kp
        Np = ref.shape[0]
        key = (Np, wa.shape[0], wo.shape[0])
        buf = bufs.get(key)
        if buf is None:
            ng = cost.n_constraints(Np)
            buf = bufs[key] = (
                np.empty((3, Np, 4)),
                np.empty((3, Np, 4)),
                np.empty((3, ng)),
                np.empty((3, Np)),
                np.empty((3, Np)),
                np.empty((3, nu)),
                np.empty((3, nu, nu)),
                np.empty((3, ng, nu)),
                np.empty(3),
                np.zeros(3, dtype=np.bool_),
                np.empty(k.work_size(Np, Nc, M, wa.shape[0], wo.shape[0])),
                np.empty(nu),
            )
        Qb, DQb, Gb, DPb, DOb, GRb, Hb, Jb, fb, hj, work, u_out = buf
        P = (
            contig(q0, dtype=np.float64),
            contig(dq0, dtype=np.float64),
            contig(ref, dtype=np.float64),
            waT,
            wa,
            wo,
            bo,
            wl,
            A,
            B,
            mode,
            Nc,
            cst,
            geo,
            work,
        )
        i, st, it, conv, viol = sk.sqp(
            P,
            contig(u0, dtype=np.float64),
            contig(lb, dtype=np.float64),
            contig(ub, dtype=np.float64),
            1 if rti else int(max_iter),
            float(tol),
            float(elastic_weight),
            -1.0 if kkt_tol is None else float(kkt_tol),
            not rti,
            float(hess_floor),
            Qb,
            DQb,
            Gb,
            DPb,
            DOb,
            GRb,
            Hb,
            Jb,
            fb,
            hj,
            u_out,
        )
        g = Gb[i].copy()
        ev = CostEval(f=float(fb[i]), g=g, D_P=DPb[i].copy(), D_O=DOb[i].copy())
        if hj[i]:
            ev.grad, ev.hess, ev.jac_g = GRb[i].copy(), Hb[i].copy(), Jb[i].copy()
        status = _STATUS[st]
        if rti and status == "max_iter":
            status = "rti"
        res = SolveResult(u_out.copy(), ev.f, ev, status, int(it), bool(conv), float(viol))
        return res, Qb[i].copy(), DQb[i].copy()

    return solve


class RtiPhases:
    """The real-time iteration split into its two phases (acados' SQP-RTI), on the fused
    evaluation of ``cost`` for ``predictor`` (:func:`compiled_rti` builds it).

    * :meth:`prepare`, before the measurement: one evaluation with derivatives at the
      *predicted* initial state ``s_pred`` and the warm start ``u_lin`` (the last solution
      shifted), with the derivatives w.r.t. the initial internal state too
      (:func:`~nmpc.controller._kernels.evaluate` with 8 more columns); the QP of one
      Gauss-Newton SQP iteration there (Hessian eigenvalues floored at ``hess_floor`` of
      the largest, as :func:`solve_rti`).
    * :meth:`feedback`, when the measurement ``s`` arrives: that QP corrected to first
      order in ``ds = s - s_pred``: gradient ``grad + H_us ds`` (``H_us``: the Gauss-Newton
      cross-curvature of inputs and initial state) and constraints ``g + J_s ds + J_u p
      >= 0``, solved once (working set of the last feedback first); the full step is taken.

    Single shooting makes the whole linearisation depend on the initial state; the
    first-order correction is what makes its preparation possible before the state is
    known. The prediction ``s_pred`` must be the model's one-step prediction from the
    previous measurement and applied input; the nearer it is to the measurement, the
    nearer the feedback is to a real-time iteration at the measured state (equal where
    ``ds = 0``, tested). No line search: the feedback has nothing to evaluate. The
    predictor's weights and the cost's margins are those at :meth:`prepare`.
    """

    def __init__(self, cost: NmpcCost, predictor: fastpred.FastPredictor, Nc: int, setup):
        from nmpc.controller import _solver_kernels as sk

        self._sk = sk
        self._k, self._cst, self._geo = setup
        self.cost = cost
        self.predictor = predictor
        self.Nc = int(Nc)
        self._bufs: dict[tuple[int, int, int], tuple] = {}
        self._prep: tuple | None = None
        self._W = np.zeros(0, dtype=np.int64)
        self._nW = 0
        self.f_pred = float("nan")
        """The cost at the prepared linearisation point (nan before a preparation)."""

    @property
    def ready(self) -> bool:
        """Whether a prepared QP waits for its measurement."""
        return self._prep is not None

    def discard(self) -> None:
        """Drop the prepared QP (and the working set)."""
        self._prep = None
        self._nW = 0

    def prepare(
        self,
        q_pred: np.ndarray,
        dq_pred: np.ndarray,
        ref: np.ndarray,
        u_lin: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
        q_ref: np.ndarray | None = None,
        hess_floor: float = 1e-4,
    ) -> bool:
        """Linearise at the predicted state ``q_pred``, ``dq_pred`` (4,) and inputs ``u_lin``
        (4 Nc,; clipped to ``lb``, ``ub``) for the references ``ref`` (Np, 3) (``q_ref``
        (Np, 4): planned postures). Returns False (and keeps nothing) where the evaluation is
        not finite."""
        self._prep = None
        k, cst, geo = self._k, self._cst, self._geo
        if q_ref is not None and cst[11] > 0.0:  # the kernel reads the plan from ref[:, 3:7]
            ref = np.concatenate([ref, q_ref], axis=1)
        kp = self.predictor.kernel_params
        assert kp is not None  # set_params keeps the kernels' shape
        waT, wa, wo, bo, A, B, mode, Ts, wl = kp
        Np, Nc = ref.shape[0], self.Nc
        nu = 4 * Nc
        n = nu + 8
        key = (Np, wa.shape[0], wo.shape[0])
        buf = self._bufs.get(key)
        if buf is None:
            ng = self.cost.n_constraints(Np)
            M = len(self.cost.obstacles)
            Am = np.zeros((ng + 2 * nu, nu))
            Am[ng + np.arange(nu), np.arange(nu)] = 1.0
            Am[ng + nu + np.arange(nu), np.arange(nu)] = -1.0
            buf = self._bufs[key] = (
                np.empty((Np, 4)),
                np.empty((Np, 4)),
                np.empty(ng),
                np.empty(Np),
                np.empty(Np),
                np.empty(n),
                np.empty((n, n)),
                np.empty((ng, n)),
                np.empty(k.work_size(Np, Nc, M, wa.shape[0], wo.shape[0], 8)),
                Am,
                np.empty(ng + 2 * nu),
                np.empty(nu),
                np.empty((nu, 8)),
                np.empty((ng, 8)),
            )
        q, dq, g, DP, DO, grad, hess, G, work, Am, b, grad_u, Hus, Js = buf
        lb = np.ascontiguousarray(lb, dtype=np.float64)
        ub = np.ascontiguousarray(ub, dtype=np.float64)
        u = np.minimum(np.maximum(np.asarray(u_lin, dtype=np.float64), lb), ub)
        q_pred = np.array(q_pred, dtype=np.float64).reshape(4)  # copies: kept until feedback
        dq_pred = np.array(dq_pred, dtype=np.float64).reshape(4)
        f = k.evaluate(
            q_pred,
            dq_pred,
            u,
            np.ascontiguousarray(ref, dtype=np.float64),
            waT,
            wa,
            wo,
            bo,
            wl,
            A,
            B,
            mode,
            Nc,
            cst,
            geo,
            True,
            q,
            dq,
            g,
            DP,
            DO,
            grad,
            hess,
            G,
            work,
        )
        ok, T, Gm = self._sk.rti_prepare_qp(
            f, g, grad, hess, G, u, lb, ub, float(hess_floor), Am, b, grad_u, Hus, Js
        )
        if not ok:
            return False
        if self._W.size != b.size:
            self._W, self._nW = np.zeros(b.size, dtype=np.int64), 0
        d_scale = 1.0 if mode[1] != 0 else float(Ts)  # internal state: [q, dq] or [q, dq Ts]
        # the buffers are overwritten by the next prepare(); feedback() consumes them first
        self._prep = (q_pred, dq_pred, d_scale, u, T, Gm, grad_u, Hus, g, Js, Am, b, lb, ub)
        self.f_pred = float(f)
        return True

    def max_deviation(self, q: np.ndarray) -> float:
        """The largest ``|q - q_pred|`` [rad] of the measured joint angles from the prepared
        prediction (inf without a preparation)."""
        prep = self._prep
        if prep is None:
            return float("inf")
        return float(np.max(np.abs(q - prep[0])))

    def feedback(self, q: np.ndarray, dq: np.ndarray, elastic_weight: float = 1e3):
        """The inputs (4 Nc,) for the measurement ``q``, ``dq`` (4,) from the prepared QP, or
        None where its QP failed (then nothing is prepared any more). Consumes the preparation."""
        prep = self._prep
        if prep is None:
            raise RuntimeError("feedback() without prepare()")
        self._prep = None
        qh, dqh, d_scale, u, T, Gm, grad, Hus, g, Js, Am, b, lb, ub = prep
        ds = np.empty(8)
        ds[:4] = q - qh
        ds[4:] = (dq - dqh) * d_scale
        u_out = np.empty(u.size)
        ok, self._nW = self._sk.rti_feedback(
            ds, u, T, Gm, grad, Hus, g, Js, Am, b, lb, ub, self._W, self._nW,
            float(elastic_weight), u_out,
        )  # fmt: skip
        return u_out if ok else None


def compiled_rti(cost: NmpcCost, predictor: Predictor, Nc: int) -> RtiPhases | None:
    """:class:`RtiPhases` for ``cost`` and ``predictor``, or None where the fused evaluation
    is not available (then ``solver = "rti"`` runs both phases after the measurement)."""
    setup = cost.kernel_setup(predictor)
    if setup is None:
        return None
    assert isinstance(predictor, fastpred.FastPredictor)  # kernel_setup checked it
    return RtiPhases(cost, predictor, Nc, setup)
