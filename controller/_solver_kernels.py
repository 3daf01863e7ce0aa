"""The dedicated SQP (:func:`nmpc.controller.solver.solve_sqp`) and its real-time
iteration compiled in one call (numba) around the fused evaluation
(:func:`nmpc.controller._kernels.evaluate`).

:func:`sqp` follows :func:`~nmpc.controller.solver.solve_sqp` step by step: the same
Hessian model (Gauss-Newton plus the structured SR1 correction, eigenvalue floor; or the
exact Hessian of the evaluation without the correction, ``cst[12]``), the
same QP (working set of the previous iteration first, then the Goldfarb-Idnani dual
active-set method, then the elastic QP), the same l1-merit line search with its
second-order correction, the same stopping tests. Only the order of some floating-point
sums differs (explicit loops instead of BLAS), so the two agree to rounding; a step
decided on a tie at rounding level may differ. With a problem this small (4 Nc
variables) the Python version spends nearly all its time in per-call overhead of numpy;
here one control step is one call.

Evaluation points live in stacked buffers (three slots: the iterate, the trial point, a
spare); slots are swapped by index, nothing is allocated per evaluation. ``P`` is the
tuple of the evaluation's fixed arguments ``(q0, dq0, ref, waT, wa, wo, bo, wl, A, B,
mode, Nc, cst, geo, work)``, as for :func:`~nmpc.controller._kernels.evaluate`.

Status codes of :func:`sqp`: :data:`CONVERGED`, :data:`MAX_ITER`, :data:`LINE_SEARCH`,
:data:`QP_FAILED`, :data:`NON_FINITE`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from nmpc.controller._kernels import evaluate

__all__ = [
    "CONVERGED",
    "LINE_SEARCH",
    "MAX_ITER",
    "NON_FINITE",
    "QP_FAILED",
    "rti_feedback",
    "rti_prepare_qp",
    "sqp",
]

CONVERGED, MAX_ITER, LINE_SEARCH, QP_FAILED, NON_FINITE = 0, 1, 2, 3, 4
_QP_OK, _QP_INFEASIBLE, _QP_MAX_ITER = 0, 1, 2


@njit(cache=True)
def _eval(u, jac, P, i, Qb, DQb, Gb, DPb, DOb, GRb, Hb, Jb, fb, hj):
    """Evaluate at ``u`` into slot ``i``; returns whether the cost and the constraints are
    finite (:func:`_eval_finite_jac` checks the derivatives)."""
    q0, dq0, ref, waT, wa, wo, bo, wl, A, B, mode, Nc, cst, geo, work = P
    f = evaluate(
        q0,
        dq0,
        u,
        ref,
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
        jac,
        Qb[i],
        DQb[i],
        Gb[i],
        DPb[i],
        DOb[i],
        GRb[i],
        Hb[i],
        Jb[i],
        work,
    )
    fb[i] = f
    hj[i] = jac
    if not math.isfinite(f):
        return False
    g = Gb[i]
    for r in range(g.size):  # noqa: SIM110 (numba: no generators in all())
        if not math.isfinite(g[r]):
            return False
    return True


@njit(cache=True)
def _eval_finite_jac(i, Gb, GRb, Hb, Jb, fb):
    """Whether slot ``i``, evaluated with derivatives, is finite throughout."""
    if not math.isfinite(fb[i]):
        return False
    for r in range(Gb.shape[1]):
        if not math.isfinite(Gb[i, r]):
            return False
    gr, H, J = GRb[i], Hb[i], Jb[i]
    for a in range(gr.size):
        if not math.isfinite(gr[a]):
            return False
        for c in range(gr.size):
            if not math.isfinite(H[a, c]):
                return False
    for r in range(J.shape[0]):
        for a in range(J.shape[1]):
            if not math.isfinite(J[r, a]):
                return False
    return True


@njit(cache=True)
def _viol(g):
    s = 0.0
    for r in range(g.size):
        if g[r] < 0.0:
            s -= g[r]
    return s


@njit(cache=True)
def _clip_step(u, alpha, p, lb, ub, out):
    for a in range(u.size):
        v = u[a] + alpha * p[a]
        out[a] = min(max(v, lb[a]), ub[a])


@njit(cache=True)
def _convexify(B, floor, reflect=False):
    """``(T, G)``: ``G`` is ``B`` with its eigenvalues raised to ``floor * max eig`` (with
    ``reflect``: their magnitudes, raised to ``floor * max |eig|``), and ``Tᵀ G T = I``."""
    n = B.shape[0]
    Bs = np.empty((n, n))
    for a in range(n):
        for c in range(n):
            Bs[a, c] = 0.5 * (B[a, c] + B[c, a])
    e, V = np.linalg.eigh(Bs)
    top = max(e[n - 1], -e[0]) if reflect else e[n - 1]
    lo = floor * max(top, 1e-300)
    T = np.empty((n, n))
    G = np.zeros((n, n))
    for c in range(n):
        ec = max(abs(e[c]) if reflect else e[c], lo)
        sc = 1.0 / math.sqrt(ec)
        for a in range(n):
            T[a, c] = V[a, c] * sc
        for a in range(n):
            va = V[a, c] * ec
            for d in range(n):
                G[a, d] += va * V[d, c]
    return T, G


@njit(cache=True)
def _qp_dual(T, c, A, b, max_iter):
    """Goldfarb-Idnani dual active set for ``min ½ xᵀGx + cᵀx  s.t.  A x >= b`` with
    ``Tᵀ G T = I`` (:func:`nmpc.controller.solver._qp_dual`): ``(x, lam, status)``."""
    n, m = c.size, b.size
    Ah = np.zeros((m, n))
    for r in range(m):
        for a in range(n):
            s = 0.0
            for d in range(n):
                s += A[r, d] * T[d, a]
            Ah[r, a] = s
    inv = np.empty(m)
    bh = np.empty(m)
    for r in range(m):
        s = 0.0
        for a in range(n):
            s += Ah[r, a] * Ah[r, a]
        nr = math.sqrt(s)
        if nr < 1e-300:
            nr = 1.0
        inv[r] = 1.0 / nr
        for a in range(n):
            Ah[r, a] *= inv[r]
        bh[r] = b[r] * inv[r]
    y = np.empty(n)
    for a in range(n):
        s = 0.0
        for d in range(n):
            s += T[d, a] * c[d]
        y[a] = -s
    Q = np.zeros((n, n))
    Ri = np.zeros((n, n))
    act = np.zeros(n, np.int64)
    ua = np.zeros(n)
    w1 = np.empty(n)
    c2 = np.empty(n)
    z = np.empty(n)
    rv = np.empty(n)
    s = np.empty(m)
    lam = np.zeros(m)
    k = 0
    it = 0
    status = _QP_OK
    while True:
        for r in range(m):
            v = 0.0
            for a in range(n):
                v += Ah[r, a] * y[a]
            s[r] = v - bh[r]
        for j in range(k):
            s[act[j]] = 0.0
        p = 0
        for r in range(1, m):
            if s[r] < s[p]:
                p = r
        if s[p] >= -1e-12 * (1.0 + abs(bh[p])):
            break
        sp, up = s[p], 0.0
        added = False
        while True:
            it += 1
            if it > max_iter:
                status = _QP_MAX_ITER
                break
            if k:
                for j in range(k):
                    v = 0.0
                    for a in range(n):
                        v += Q[a, j] * Ah[p, a]
                    w1[j] = v
                for a in range(n):
                    v = Ah[p, a]
                    for j in range(k):
                        v -= Q[a, j] * w1[j]
                    z[a] = v
                for j in range(k):
                    v = 0.0
                    for a in range(n):
                        v += Q[a, j] * z[a]
                    c2[j] = v
                for a in range(n):
                    v = 0.0
                    for j in range(k):
                        v += Q[a, j] * c2[j]
                    z[a] -= v
                for j in range(k):
                    w1[j] += c2[j]
                for j in range(k):
                    v = 0.0
                    for i2 in range(k):
                        v += Ri[j, i2] * w1[i2]
                    rv[j] = v
            else:
                for a in range(n):
                    z[a] = Ah[p, a]
            zz = 0.0
            for a in range(n):
                zz += z[a] * z[a]
            t2 = -sp / zz if zz > 1e-24 else np.inf
            t1, drop = np.inf, -1
            for j in range(k):
                if rv[j] > 1e-14:
                    tj = ua[j] / rv[j]
                    if tj < t1:
                        t1, drop = tj, j
            if t1 == np.inf and t2 == np.inf:
                status = _QP_INFEASIBLE
                break
            t = t1 if t1 < t2 else t2
            if t2 < np.inf:
                for a in range(n):
                    y[a] = y[a] + t * z[a]
                sp += t * zz
            for j in range(k):
                ua[j] -= t * rv[j]
            up += t
            if t2 <= t1:
                nz = zz**0.5
                for a in range(n):
                    Q[a, k] = z[a] / nz
                for j in range(k):
                    Ri[j, k] = rv[j] * (-1.0 / nz)
                Ri[k, k] = 1.0 / nz
                ua[k] = up
                act[k] = p
                k += 1
                added = True
                break
            for j in range(drop, k - 1):
                act[j] = act[j + 1]
                ua[j] = ua[j + 1]
            k -= 1
            Q[:] = 0.0
            Ri[:] = 0.0
            if k:
                M = np.empty((n, k))
                for j in range(k):
                    for a in range(n):
                        M[a, j] = Ah[act[j], a]
                Qn, Rn = np.linalg.qr(M)
                Rinv = np.linalg.inv(Rn)
                for j in range(k):
                    for a in range(n):
                        Q[a, j] = Qn[a, j]
                    for i2 in range(k):
                        Ri[j, i2] = Rinv[j, i2]
        if not added:
            break
    x = np.empty(n)
    for a in range(n):
        v = 0.0
        for d in range(n):
            v += T[a, d] * y[d]
        x[a] = v
    if status == _QP_OK:
        for j in range(k):
            lam[act[j]] = max(ua[j], 0.0) * inv[act[j]]
    return x, lam, status


@njit(cache=True)
def _qp_on_working_set(G, c, A, b, W, nW):
    """The QP with the rows ``W[:nW]`` as equalities, solved by its KKT system: ``(ok, x,
    lam)``, ``ok`` only if that is the QP's KKT point
    (:func:`nmpc.controller.solver._qp_on_working_set`)."""
    n, m, k = c.size, b.size, nW
    x = np.zeros(n)
    lam = np.zeros(m)
    if k > n:
        return False, x, lam
    K = np.zeros((n + k, n + k))
    rhs = np.empty(n + k)
    for a in range(n):
        for d in range(n):
            K[a, d] = G[a, d]
        rhs[a] = -c[a]
    for j in range(k):
        for a in range(n):
            K[a, n + j] = -A[W[j], a]
            K[n + j, a] = A[W[j], a]
        rhs[n + j] = b[W[j]]
    try:
        sol = np.linalg.solve(K, rhs)
    except Exception:  # singular
        return False, x, lam
    for j in range(n + k):
        if not math.isfinite(sol[j]):
            return False, x, lam
    for j in range(k):
        if sol[n + j] < 0.0:
            return False, x, lam
    for a in range(n):
        x[a] = sol[a]
    bmax = 0.0
    for r in range(m):
        bmax = max(bmax, abs(b[r]))
    worst = np.inf
    for r in range(m):
        v = -b[r]
        for a in range(n):
            v += A[r, a] * x[a]
        worst = min(worst, v)
    if m and worst < -1e-10 * (1.0 + bmax):
        return False, x, lam
    cmax = 0.0
    for a in range(n):
        cmax = max(cmax, abs(c[a]))
    for a in range(n):
        v = c[a]
        for d in range(n):
            v += G[a, d] * x[d]
        for j in range(k):
            v -= A[W[j], a] * sol[n + j]
        if abs(v) > 1e-9 * (1.0 + cmax):
            return False, x, lam
    for j in range(k):
        lam[W[j]] = sol[n + j]
    return True, x, lam


@njit(cache=True)
def _elastic_qp(T, c, A, b, ng, weight):
    """The QP with one shared slack on the ``ng`` linearised rows
    (:func:`nmpc.controller.solver._elastic_qp`)."""
    n, m = c.size, b.size
    Ae = np.zeros((m + 1, n + 1))
    Ae[:m, :n] = A
    for r in range(ng):
        Ae[r, n] = 1.0
    Ae[m, n] = 1.0
    be = np.zeros(m + 1)
    be[:m] = b
    Te = np.zeros((n + 1, n + 1))
    Te[:n, :n] = T
    Te[n, n] = 1.0 / math.sqrt(1e-6 * weight)
    ce = np.zeros(n + 1)
    ce[:n] = c
    ce[n] = weight
    x, lam, st = _qp_dual(Te, ce, Ae, be, 200)
    return x[:n].copy(), lam[:m].copy(), st


@njit(cache=True)
def _qp_step(T, G, c, A, b, W, nW, ng, elastic_weight):
    """The SQP's QP (:func:`nmpc.controller.solver._qp_step`): the working set ``W[:nW]``
    first, then the dual active-set method, then the elastic QP; ``(ok, p, lam)``, ``ok``
    False where all three failed."""
    ok, p, lam = _qp_on_working_set(G, c, A, b, W, nW)
    if ok:
        return True, p, lam
    p, lam, st = _qp_dual(T, c, A, b, 200)
    if st == _QP_OK:
        return True, p, lam
    p, lam, st = _elastic_qp(T, c, A, b, ng, elastic_weight)
    return st == _QP_OK, p, lam


@njit(cache=True)
def _active_set(lam, W):
    """The rows with a positive multiplier into ``W``; returns their number."""
    nW = 0
    for r in range(lam.size):
        if lam[r] > 0.0:
            W[nW] = r
            nW += 1
    return nW


@njit(cache=True)
def sqp(
    P,
    u0,
    lb,
    ub,
    max_iter,
    tol,
    elastic_weight,
    kkt_tol,
    final_derivatives,
    hess_floor,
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
):
    """The dedicated SQP from ``u0`` (clipped to ``lb``, ``ub``); ``kkt_tol < 0`` means the
    default stopping test. Buffers: three evaluation slots (``Qb`` (3, Np, 4) …, ``fb``
    (3,) costs, ``hj`` (3,) bool: derivatives present). Writes the solution to ``u_out``;
    returns ``(slot, status, iterations, converged, max_violation)``: the slot holds the
    evaluation at the solution; ``max_violation`` is the largest ``-g`` there (at least 0;
    infinite after a non-finite evaluation)."""
    n = u0.size
    u = np.empty(n)
    _clip_step(u0, 0.0, u0, lb, ub, u)
    cur, new, alt = 0, 1, 2
    ok0 = _eval(u, True, P, cur, Qb, DQb, Gb, DPb, DOb, GRb, Hb, Jb, fb, hj)
    if not (ok0 and _eval_finite_jac(cur, Gb, GRb, Hb, Jb, fb)):
        u_out[:] = u
        return cur, NON_FINITE, 0, False, np.inf
    ng = Gb.shape[1]
    m = ng + 2 * n
    A = np.zeros((m, n))
    for a in range(n):
        A[ng + a, a] = 1.0
        A[ng + n + a, a] = -1.0
    b = np.empty(m)
    b2 = np.empty(m)
    S = np.zeros((n, n))
    B = np.empty((n, n))
    rho = 0.0
    gmax = 0.0
    g0 = Gb[cur]
    for r in range(ng):
        gmax = max(gmax, abs(g0[r]))
    scale_g = 1.0 + gmax
    W = np.empty(m, np.int64)
    nW = 0
    for r in range(ng):
        if g0[r] <= 1e-6 * scale_g:
            W[nW] = r
            nW += 1
    Jp = np.empty(ng)
    gl = np.empty(ng)
    un = np.empty(n)
    un2 = np.empty(n)
    Gp = np.empty(n)
    sv = np.empty(n)
    yv = np.empty(n)
    rvec = np.empty(n)
    full_ok = False
    cst = P[12]
    secant = not (cst.shape[0] > 12 and cst[12] != 0.0)  # the exact Hessian needs no secant
    status, converged, it = MAX_ITER, False, 0
    for it in range(1, max_iter + 1):
        g, grad, hess, J, f = Gb[cur], GRb[cur], Hb[cur], Jb[cur], fb[cur]
        for a in range(n):
            for c in range(n):
                B[a, c] = hess[a, c] + S[a, c]
        # an exact Hessian is indefinite where the problem is: its negative curvature
        # reflected (the magnitudes, not a floor that makes those directions flat)
        T, G = _convexify(B, hess_floor, not secant)
        for r in range(ng):
            for a in range(n):
                A[r, a] = J[r, a]
            b[r] = -g[r]
        for a in range(n):
            b[ng + a] = lb[a] - u[a]
            b[ng + n + a] = u[a] - ub[a]
        ok, p, lam = _qp_step(T, G, grad, A, b, W, nW, ng, elastic_weight)
        if not ok:
            status = QP_FAILED
            break
        nW = _active_set(lam, W)
        v0 = _viol(g)
        gp = 0.0
        pGp = 0.0
        pmax = 0.0
        umax = 0.0
        Gpmax = 0.0
        for a in range(n):
            gp += grad[a] * p[a]
            v = 0.0
            for c in range(n):
                v += G[a, c] * p[c]
            Gp[a] = v
            pGp += p[a] * v
            pmax = max(pmax, abs(p[a]))
            umax = max(umax, abs(u[a]))
            Gpmax = max(Gpmax, abs(v))
        model = -(gp + 0.5 * pGp)
        if kkt_tol >= 0.0:
            done = v0 <= 1e-9 and Gpmax <= kkt_tol
        else:
            done = v0 <= 1e-9 and (pmax <= tol * (1.0 + umax) or model <= tol * (1.0 + abs(f)))
        if done:
            status, converged = CONVERGED, True
            break
        lmax = 0.0
        for r in range(ng):
            lmax = max(lmax, lam[r])
        rho = max(rho, 1.1 * lmax + 1e-6)
        for r in range(ng):
            v = 0.0
            for a in range(n):
                v += J[r, a] * p[a]
            Jp[r] = v
            gl[r] = g[r] + v
        vlin = _viol(gl)
        phi0 = f + rho * v0
        D = min(gp + rho * (vlin - v0), -0.5 * pGp)
        _clip_step(u, 1.0, p, lb, ub, un)
        okn = _eval(un, full_ok, P, new, Qb, DQb, Gb, DPb, DOb, GRb, Hb, Jb, fb, hj)
        phin = fb[new] + rho * _viol(Gb[new]) if okn else np.inf
        accepted = phin <= phi0 + 1e-4 * D
        if not accepted and math.isfinite(phin) and ng:
            # second-order correction: the linearised rows shifted by their error at u + p
            b2[:] = b
            gn = Gb[new]
            for r in range(ng):
                b2[r] = -(gn[r] - Jp[r])
            ok2, p2, _ = _qp_on_working_set(G, grad, A, b2, W, nW)
            st2 = _QP_OK
            if not ok2:
                p2, _, st2 = _qp_dual(T, grad, A, b2, 200)
            if st2 == _QP_OK:
                _clip_step(u, 1.0, p2, lb, ub, un2)
                ok3 = _eval(un2, False, P, alt, Qb, DQb, Gb, DPb, DOb, GRb, Hb, Jb, fb, hj)
                if ok3 and fb[alt] + rho * _viol(Gb[alt]) <= phi0 + 1e-4 * D:
                    accepted = True
                    un[:] = un2
                    new, alt = alt, new
        full_ok = accepted
        alpha = 1.0
        while not accepted and alpha > 1e-6:
            if math.isfinite(phin):
                den = 2.0 * (phin - phi0 - alpha * D)
                a_new = -D * alpha * alpha / den if den > 0.0 else 0.5 * alpha
                alpha = min(max(a_new, 0.25 * alpha), 0.5 * alpha)
            else:
                alpha *= 0.25
            _clip_step(u, alpha, p, lb, ub, un)
            okn = _eval(un, False, P, new, Qb, DQb, Gb, DPb, DOb, GRb, Hb, Jb, fb, hj)
            phin = fb[new] + rho * _viol(Gb[new]) if okn else np.inf
            accepted = phin <= phi0 + 1e-4 * alpha * D
        if not accepted:
            status = LINE_SEARCH
            converged = kkt_tol < 0.0 and v0 <= 1e-9 and model <= 1e3 * tol * (1.0 + abs(f))
            break
        if it == max_iter and not final_derivatives:
            u[:] = un
            cur, new = new, cur
            break
        if not hj[new]:
            _eval(un, True, P, new, Qb, DQb, Gb, DPb, DOb, GRb, Hb, Jb, fb, hj)
        if not _eval_finite_jac(new, Gb, GRb, Hb, Jb, fb):
            u_out[:] = un
            return new, NON_FINITE, it, False, np.inf
        if secant:
            _sr1(S, u, un, grad, J, lam, GRb[new], Hb[new], Jb[new], sv, yv, rvec)
        u[:] = un
        cur, new = new, cur
    u_out[:] = u
    vmax = 0.0
    gc = Gb[cur]
    for r in range(ng):
        vmax = max(vmax, -gc[r])
    return cur, status, it, converged, vmax


@njit(cache=True)
def _sr1(S, u, un, grad, J, lam, grad_n, hess_n, J_n, sv, yv, rvec):
    """The structured SR1 update of the correction ``S``: ``(hess_n + S) s = y`` on the
    secant ``s = un - u`` of the Lagrangian's gradient."""
    n = u.size
    ng = J.shape[0]
    for a in range(n):
        sv[a] = un[a] - u[a]
    for a in range(n):
        v = grad_n[a] - grad[a]
        for r in range(ng):
            v -= (J_n[r, a] - J[r, a]) * lam[r]
        yv[a] = v
    den = 0.0
    nr = 0.0
    ns = 0.0
    for a in range(n):
        v = yv[a]
        for c in range(n):
            v -= (hess_n[a, c] + S[a, c]) * sv[c]
        rvec[a] = v
        den += v * sv[a]
        nr += v * v
        ns += sv[a] * sv[a]
    if abs(den) > 1e-8 * math.sqrt(nr) * math.sqrt(ns) and den != 0.0:
        for a in range(n):
            for c in range(n):
                S[a, c] += rvec[a] * rvec[c] / den


@njit(cache=True)
def rti_feedback(ds, u_lin, T, Gm, grad, Hus, g, Js, A, b, lb, ub, W, nW, elastic_weight, u_out):
    """The feedback phase of a split real-time iteration: the QP prepared at the predicted
    initial state, corrected to first order for the measured one, ``ds = s - s_pred``
    (8,), and solved once; the full step is taken.

    The prepared QP (:meth:`nmpc.controller.solver.RtiPhases.prepare`): ``min ½ pᵀ Gm p +
    (grad + Hus ds)ᵀ p  s.t.  A p >= b``, the first ``g.size`` rows of ``A`` the constraint
    Jacobian and ``b`` there ``-(g + Js ds)`` (written here), the rest the input bounds
    about ``u_lin``; ``Tᵀ Gm T = I``; the working set ``W[:nW]`` is tried first. Writes
    ``u_lin + p`` (clipped to ``lb``, ``ub``) to ``u_out`` and the new working set to
    ``W``; returns ``(ok, nW)``: ``ok`` False where every QP (the elastic one too) failed."""
    n, ng, nx = u_lin.size, g.size, ds.size
    c = np.empty(n)
    for a in range(n):
        v = grad[a]
        for k in range(nx):
            v += Hus[a, k] * ds[k]
        c[a] = v
    for r in range(ng):
        v = g[r]
        for k in range(nx):
            v += Js[r, k] * ds[k]
        b[r] = -v
    ok, p, lam = _qp_step(T, Gm, c, A, b, W, nW, ng, elastic_weight)
    if not ok:
        u_out[:] = u_lin
        return False, nW
    _clip_step(u_lin, 1.0, p, lb, ub, u_out)
    return True, _active_set(lam, W)


@njit(cache=True)
def rti_prepare_qp(f, g, grad, hess, G, u, lb, ub, hess_floor, Am, b, grad_u, Hus, Js):
    """The preparation phase's QP from an evaluation with the initial-state columns
    (:func:`~nmpc.controller._kernels.evaluate` with ``grad`` (n + nx,) …): the input
    block's Gauss-Newton Hessian convexified (floor ``hess_floor``), the gradient
    ``grad_u``, the cross-curvature ``Hus`` (n, nx), the constraint Jacobian into the first
    rows of ``Am`` (whose bound rows the caller has set) and its state block ``Js``, and the
    bound rows of ``b`` about ``u``. Returns ``(ok, T, Gm)``; ``ok`` False (nothing usable)
    where anything evaluated is not finite."""
    n, ng = u.size, g.size
    nx = grad.size - n
    ok = math.isfinite(f)
    for r in range(ng):
        ok = ok and math.isfinite(g[r])
        for a in range(n + nx):
            ok = ok and math.isfinite(G[r, a])
    for a in range(n + nx):
        ok = ok and math.isfinite(grad[a])
        for c in range(n + nx):
            ok = ok and math.isfinite(hess[a, c])
    if not ok:
        return False, np.empty((0, 0)), np.empty((0, 0))
    B = np.empty((n, n))
    for a in range(n):
        grad_u[a] = grad[a]
        for c in range(n):
            B[a, c] = hess[a, c]
        for k in range(nx):
            Hus[a, k] = hess[a, n + k]
        b[ng + a] = lb[a] - u[a]
        b[ng + n + a] = u[a] - ub[a]
    for r in range(ng):
        for a in range(n):
            Am[r, a] = G[r, a]
        for k in range(nx):
            Js[r, k] = G[r, n + k]
    T, Gm = _convexify(B, hess_floor)
    return True, T, Gm
