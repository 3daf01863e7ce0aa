"""Compiled (numba) kernels of the NMPC's hot path, for one-hidden-layer tanh nets.

:func:`rollout` is :meth:`FastPredictor.rollout_jac <nmpc.controller.fastpred.FastPredictor.rollout_jac>`
in one loop, with the Jacobian taken directly w.r.t. a decision vector ``u`` of
``Nc`` held input steps (``V(k+j) = u[min(j, Nc-1)]``; ``Nc = Np`` gives d/dV).
:func:`evaluate` fuses that rollout with cost eq. 10, the constraints, the gradient,
the Gauss-Newton Hessian and the constraint Jacobian of
:meth:`NmpcCost.evaluate <nmpc.controller.cost.NmpcCost.evaluate>`: one call per
solver evaluation. The arithmetic follows the numpy code step by step (results
agree to rounding, ~1e-15 relative); ``fastmath`` is off.

The kernels are compiled on first use and cached next to this file
(``cache=True``), so later processes load them. This module imports numba; the
package imports it lazily, through ``nmpc.controller.fastpred._kernels()``, which
returns None when numba is missing or the environment variable ``NMPC_NO_NUMBA``
is set (non-empty, not ``0``): the numpy code is used then.

Arguments (packed: fewer arguments make each call cheaper); all arrays float64
and C-contiguous unless said otherwise:

* weights ``wa`` (4 H, 13) first layer on ``[s, V, 1]`` and its transpose ``waT``,
  ``wo`` (4 n_out, H) output
  rows (row ``r`` reads the hidden block of joint ``r % 4``), ``bo`` (4 n_out,),
  ``wl`` (4 n_out, 13) a linear term ``y += wl [s, V, 1]`` (zeros when the nets have none),
  ``A`` (8, 8), ``B`` (8, 4 n_out): the state update ``s' = A s + B y``; see
  :class:`~nmpc.controller.fastpred.FastPredictor`.
* ``mode`` int64 (2,): ``[simple, vel]``; ``simple``: ``s' = [q + y, y]``;
  ``vel``: the internal ``d`` is dq (else ``d = q(k) - q(k-1)``, dq = d / Ts).
* ``cst`` float64: ``[Ts, cP, eP0, cR, eO0, delta², kappa, dq_max, d_min, hard, has_qlim,
  W_posture, exact]``; ``exact`` (not 0): the Hessian :func:`evaluate` returns w.r.t. the
  inputs is the exact one of the cost (:func:`exact_hessian`), not the Gauss-Newton one.
* ``geo`` float64 (3 + 3 + 8 + 4 M,): ``[L (3), 1/L² (3), q_min (4), q_max (4), centres (M, 3), r (M)]``
  (``r``: sphere radius plus link radius).
* ``work``: a scratch buffer of at least :func:`work_size` entries, reused between calls.

Outputs are written into the arrays passed in; the constraint rows are ordered as in
:meth:`NmpcCost.evaluate <nmpc.controller.cost.NmpcCost.evaluate>`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "evaluate",
    "exact_hessian",
    "outer_hessian",
    "recursive_update",
    "rollout",
    "shared_context_update",
    "work_size",
]


def work_size(Np: int, Nc: int, M: int, nh: int, no: int, nx: int = 0) -> int:
    """Length of the float64 scratch buffer ``work`` of :func:`rollout` and :func:`evaluate`
    (``nx = 8``: with the derivatives w.r.t. the initial state too)."""
    nu, n3 = 4 * Nc + nx, max(3 * M, 1)
    roll = 8 + 8 + 13 + 2 * nh + no + 12 + 16 * nu + no * nu
    cost = 8 * Np * nu + 4 * Np + 4 * Np + 12 * Np + 2 * Np + 3 * Np + 2 * Np
    cost += Np * n3 * 6 + 2 * Np + Np * 12 * nu + 8 * nu
    return roll + cost


@njit(cache=True)
def _take(work, off, n):
    return work[off : off + n], off + n


@njit(cache=True)
def rollout(
    q0, dq0, u, waT, wa, wo, bo, wl, A, B, mode, Nc, Ts, Np, jac, q, dq, dq_du, ddq_du, work
):
    """Rollout from ``q0``, ``dq0`` (4,) [rad, rad/s] for the held inputs ``u`` (4 Nc,) [V]: fills ``q``,
    ``dq`` (Np, 4) and, with ``jac``, ``dq_du``, ``ddq_du`` (Np, 4, 4 Nc). ``waT`` is
    ``wa`` transposed (13, 4 H), contiguous; ``work``: see :func:`work_size`.

    With ``dq_du`` (Np, 4, 4 Nc + 8) the last 8 columns are the derivatives w.r.t. the
    initial internal state ``s0 = [q0, d0]`` (``d0 = dq0``, or ``dq0 Ts`` without ``vel``),
    for a real-time iteration's feedback on the measured state."""
    simple, vel = mode[0] != 0, mode[1] != 0
    nu = dq_du.shape[2]  # columns: the 4 Nc inputs, then (optionally) the 8 initial states
    nin = 4 * Nc
    nh = wa.shape[0]
    H = nh // 4
    no = wo.shape[0]
    scale = 1.0 if vel else 1.0 / Ts
    o = 0
    s, o = _take(work, o, 8)
    sn, o = _take(work, o, 8)
    x, o = _take(work, o, 13)
    a, o = _take(work, o, nh)
    c, o = _take(work, o, nh)
    y, o = _take(work, o, no)
    r, o = _take(work, o, 12)
    Tf, o = _take(work, o, 8 * nu)
    Tnf, o = _take(work, o, 8 * nu)
    Dyf, o = _take(work, o, no * nu)
    T = Tf.reshape((8, nu))  # d s / d u
    Tn = Tnf.reshape((8, nu))
    Dy = Dyf.reshape((no, nu))
    for k in range(4):
        s[k] = q0[k]
        s[4 + k] = dq0[k] if vel else dq0[k] * Ts
    for k in range(8 * nu):
        Tf[k] = 0.0
    if nu > nin:
        for k in range(8):
            T[k, nin + k] = 1.0
    x[12] = 1.0
    for j in range(Np):
        hj = j if j < Nc else Nc - 1
        for k in range(8):
            x[k] = s[k]
        for k in range(4):
            x[8 + k] = u[4 * hj + k]
        # first layer, all four nets at once; each row summed over k in order
        for h in range(nh):
            a[h] = 0.0
        for k in range(13):
            xk = x[k]
            for h in range(nh):
                a[h] += waT[k, h] * xk
        for h in range(nh):
            a[h] = math.tanh(a[h])
            c[h] = 1.0 - a[h] * a[h]
        for oo in range(no):
            b0 = (oo % 4) * H
            acc = 0.0
            for h in range(H):
                acc += wo[oo, h] * a[b0 + h]
            for k in range(13):
                acc += wl[oo, k] * x[k]
            y[oo] = bo[oo] + acc
            if jac:
                # d y / d [s, V_j] = sum_h wo (1 - a²) wa + wl, then through T and d V_j / d u
                for k in range(12):
                    r[k] = wl[oo, k]
                for h in range(H):
                    w = wo[oo, h]
                    ch = c[b0 + h]
                    for k in range(12):
                        r[k] += w * (ch * wa[b0 + h, k])
                for col in range(nu):
                    acc = 0.0
                    for k in range(8):
                        acc += r[k] * T[k, col]
                    Dy[oo, col] = acc
                for k in range(4):
                    Dy[oo, 4 * hj + k] += r[8 + k]
        if simple:
            for k in range(4):
                s[k] += y[k]
                s[4 + k] = y[k]
            if jac:
                for k in range(4):
                    for col in range(nu):
                        T[k, col] += Dy[k, col]
                        T[4 + k, col] = Dy[k, col]
        else:
            for k in range(8):
                acc = 0.0
                for m in range(8):
                    acc += A[k, m] * s[m]
                acc2 = 0.0
                for m in range(no):
                    acc2 += B[k, m] * y[m]
                sn[k] = acc + acc2
            for k in range(8):
                s[k] = sn[k]
            if jac:
                for k in range(8):
                    for col in range(nu):
                        acc = 0.0
                        for m in range(8):
                            acc += A[k, m] * T[m, col]
                        acc2 = 0.0
                        for m in range(no):
                            acc2 += B[k, m] * Dy[m, col]
                        Tn[k, col] = acc + acc2
                for k in range(8 * nu):
                    Tf[k] = Tnf[k]
        for k in range(4):
            q[j, k] = s[k]
            dq[j, k] = s[4 + k] if vel else s[4 + k] / Ts
        if jac:
            for k in range(4):
                for col in range(nu):
                    dq_du[j, k, col] = T[k, col]
                    ddq_du[j, k, col] = T[4 + k, col] * scale
    return o


@njit(cache=True)
def evaluate(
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
    q,
    dq,
    g,
    DP_out,
    DO_out,
    grad,
    hess,
    G,
    work,
):
    """Rollout + cost + constraints (+ gradient, Gauss-Newton Hessian, constraint Jacobian
    with ``jac``) at ``u``; fills the output arrays and returns the cost ``f``.

    ``grad`` (4 Nc + 8,), ``hess`` (4 Nc + 8, 4 Nc + 8) and ``G`` (ng, 4 Nc + 8) take the
    derivatives w.r.t. the initial internal state ``s0`` too (see :func:`rollout`): the
    Gauss-Newton cross-curvature ``hess[:4 Nc, 4 Nc:]`` and ``G[:, 4 Nc:]`` are what a
    real-time iteration's feedback needs to correct the prepared QP for the measured state."""
    Np = ref.shape[0]
    nu = grad.shape[0]  # derivative columns: 4 Nc, or 4 Nc + 8 with the initial state
    Ts, cP, eP0, cR, eO0 = cst[0], cst[1], cst[2], cst[3], cst[4]
    delta2, kappa, dq_max, d_min = cst[5], cst[6], cst[7], cst[8]
    hard, has_qlim = cst[9] != 0.0, cst[10] != 0.0
    # the posture term W Σ_j |q_j - q_plan_j|², with q_plan in columns 3..6 of ref
    Wq = cst[11] if ref.shape[1] >= 7 else 0.0
    M = (geo.shape[0] - 14) // 4
    nd3 = 3 * M
    n3 = max(nd3, 1)
    # scratch, after the rollout's part of work
    o = 8 + 8 + 13 + 2 * wa.shape[0] + wo.shape[0] + 12 + 16 * nu + wo.shape[0] * nu
    f1, o = _take(work, o, 4 * Np * nu)
    f2, o = _take(work, o, 4 * Np * nu)
    dq_du = f1.reshape((Np, 4, nu))
    ddq_du = f2.reshape((Np, 4, nu))
    rollout(
        q0, dq0, u, waT, wa, wo, bo, wl, A, B, mode, Nc, Ts, Np, jac, q, dq, dq_du, ddq_du, work
    )
    f1, o = _take(work, o, 4 * Np)
    R = f1.reshape((Np, 4))
    f1, o = _take(work, o, 4 * Np)
    Z = f1.reshape((Np, 4))
    f1, o = _take(work, o, 12 * Np)
    pts = f1.reshape((Np, 4, 3))
    c1, o = _take(work, o, Np)
    s1, o = _take(work, o, Np)
    f1, o = _take(work, o, 3 * Np)
    e = f1.reshape((Np, 3))
    DP, o = _take(work, o, Np)
    expP, o = _take(work, o, Np)
    f1, o = _take(work, o, Np * n3)
    dd = f1.reshape((Np, n3))
    f1, o = _take(work, o, Np * n3)
    tt = f1.reshape((Np, n3))
    f1, o = _take(work, o, Np * n3 * 3)
    nrm = f1.reshape((Np, n3, 3))
    f1, o = _take(work, o, Np * n3)
    z = f1.reshape((Np, n3))
    zs, o = _take(work, o, Np)
    expO, o = _take(work, o, Np)
    # forward kinematics: radial R and height Z of points 0..3 in the arm plane, then q1
    sumP = 0.0
    for j in range(Np):
        c1[j] = math.cos(q[j, 0])
        s1[j] = math.sin(q[j, 0])
        R[j, 0] = 0.0
        Z[j, 0] = 0.0
        phi = 0.0
        for k in range(3):
            phi += q[j, 1 + k]
            R[j, k + 1] = R[j, k] + geo[k] * math.cos(phi)
            Z[j, k + 1] = Z[j, k] + geo[k] * math.sin(phi)
        for k in range(4):
            pts[j, k, 0] = c1[j] * R[j, k]
            pts[j, k, 1] = s1[j] * R[j, k]
            pts[j, k, 2] = Z[j, k]
        n2 = 0.0
        for k in range(3):
            e[j, k] = pts[j, 3, k] - ref[j, k]
            n2 += e[j, k] * e[j, k]
        DP[j] = math.sqrt(n2 + delta2)
        DP_out[j] = math.sqrt(n2)
        expP[j] = math.exp(DP[j])
        sumP += expP[j] - eP0
    f = cP * sumP
    if Wq > 0.0:
        sumQ = 0.0
        for j in range(Np):
            for k in range(4):
                dqr = q[j, k] - ref[j, 3 + k]
                sumQ += dqr * dqr
        f += Wq * sumQ
    oc = 14  # offset of the centres in geo
    orr = oc + 3 * M
    if M > 0:
        sumO = 0.0
        for j in range(Np):
            dmin = np.inf
            for sg in range(3):
                ab0 = pts[j, sg + 1, 0] - pts[j, sg, 0]
                ab1 = pts[j, sg + 1, 1] - pts[j, sg, 1]
                ab2 = pts[j, sg + 1, 2] - pts[j, sg, 2]
                for m in range(M):
                    p = sg * M + m
                    ac0 = geo[oc + 3 * m] - pts[j, sg, 0]
                    ac1 = geo[oc + 3 * m + 1] - pts[j, sg, 1]
                    ac2 = geo[oc + 3 * m + 2] - pts[j, sg, 2]
                    t = (ac0 * ab0 + ac1 * ab1 + ac2 * ab2) * geo[3 + sg]
                    t = max(t, 0.0)
                    t = min(t, 1.0)
                    v0 = ac0 - t * ab0
                    v1 = ac1 - t * ab1
                    v2 = ac2 - t * ab2
                    dist = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
                    dv = max(dist, 1e-12)
                    nrm[j, p, 0] = v0 / dv
                    nrm[j, p, 1] = v1 / dv
                    nrm[j, p, 2] = v2 / dv
                    tt[j, p] = t
                    dd[j, p] = dist - geo[orr + m]
                    if dd[j, p] < dmin or dd[j, p] != dd[j, p]:  # NaN propagates, as in numpy
                        dmin = dd[j, p]
            acc = 0.0
            for p in range(nd3):
                z[j, p] = math.exp(-kappa * (dd[j, p] - dmin))
                acc += z[j, p]
            zs[j] = acc
            DOs = dmin - math.log(acc) / kappa  # soft minimum
            expO[j] = math.exp(-DOs)
            sumO += expO[j] - eO0
            DO_out[j] = dmin
        f += cR * sumO
    else:
        for j in range(Np):
            DO_out[j] = np.inf
        f -= cR * eO0 * Np
    # constraints g >= 0: velocity rows, clearance rows, joint-position rows
    nv = 4 * Np
    for j in range(Np):
        for k in range(4):
            g[4 * j + k] = dq_max - dq[j, k]
            g[nv + 4 * j + k] = dq_max + dq[j, k]
    n_c = Np * nd3 if hard else 0
    if hard:
        for j in range(Np):
            for p in range(nd3):
                g[2 * nv + j * nd3 + p] = dd[j, p] - d_min
    oq = 2 * nv + n_c
    if has_qlim:
        for j in range(Np):
            for k in range(4):
                g[oq + 4 * j + k] = geo[10 + k] - q[j, k]
                g[oq + nv + 4 * j + k] = q[j, k] - geo[6 + k]
    if not jac:
        return f
    f1, o = _take(work, o, Np * 12 * nu)
    Pu = f1.reshape((Np, 4, 3, nu))  # d point / d u
    CQ, o = _take(work, o, nu)
    CZQ, o = _take(work, o, nu)
    CRQ, o = _take(work, o, nu)
    nd, o = _take(work, o, nu)
    aw, o = _take(work, o, nu)
    bw, o = _take(work, o, nu)
    dDO, o = _take(work, o, nu)
    gO, o = _take(work, o, nu)
    # through the planar Jacobian: cumulative sums over joints 2..4
    for j in range(Np):
        for col in range(nu):
            CQ[col] = 0.0
            CZQ[col] = 0.0
            CRQ[col] = 0.0
            for k in range(3):
                Pu[j, 0, k, col] = 0.0
        for k in range(3):
            Rk, Zk = R[j, k + 1], Z[j, k + 1]
            for col in range(nu):
                qu = dq_du[j, k + 1, col]
                CQ[col] += qu
                CZQ[col] += Z[j, k] * qu
                CRQ[col] += R[j, k] * qu
                dR = CZQ[col] - Zk * CQ[col]
                dZ = Rk * CQ[col] - CRQ[col]
                Rq1 = Rk * dq_du[j, 0, col]
                Pu[j, k + 1, 0, col] = c1[j] * dR - s1[j] * Rq1
                Pu[j, k + 1, 1, col] = s1[j] * dR + c1[j] * Rq1
                Pu[j, k + 1, 2, col] = dZ
    # the exact Hessian (cst[12]) is formed afterwards: no Gauss-Newton terms then
    gn = not (cst.shape[0] > 12 and cst[12] != 0.0 and nu == 4 * Nc)
    for i in range(nu):
        grad[i] = 0.0
        gO[i] = 0.0
        for k in range(nu):
            hess[i, k] = 0.0
    for j in range(Np):
        w1 = cP * expP[j]
        sa = math.sqrt(w1 / DP[j])
        sb = math.sqrt(w1)
        n0, n1, n2 = e[j, 0] / DP[j], e[j, 1] / DP[j], e[j, 2] / DP[j]
        for col in range(nu):
            nd[col] = n0 * Pu[j, 3, 0, col] + n1 * Pu[j, 3, 1, col] + n2 * Pu[j, 3, 2, col]
            grad[col] += w1 * nd[col]
            bw[col] = nd[col] * sb
        # Gauss-Newton curvature of the tracking term (see NmpcCost.evaluate)
        for k in range(3 if gn else 0):
            for col in range(nu):
                aw[col] = Pu[j, 3, k, col] * sa
            for i in range(nu):
                for col in range(nu):
                    hess[i, col] += aw[i] * aw[col]
        for i in range(nu if gn else 0):
            for col in range(nu):
                hess[i, col] += bw[i] * bw[col]
        if M > 0:
            for col in range(nu):
                dDO[col] = 0.0
            for sg in range(3):
                for m in range(M):
                    p = sg * M + m
                    wsm = z[j, p] / zs[j]
                    t = tt[j, p]
                    m0, m1, m2 = nrm[j, p, 0], nrm[j, p, 1], nrm[j, p, 2]
                    tm0, tm1, tm2 = t * m0, t * m1, t * m2
                    for col in range(nu):
                        pa0 = Pu[j, sg, 0, col]
                        pa1 = Pu[j, sg, 1, col]
                        pa2 = Pu[j, sg, 2, col]
                        X = m0 * pa0 + m1 * pa1 + m2 * pa2
                        Y = (
                            tm0 * (Pu[j, sg + 1, 0, col] - pa0)
                            + tm1 * (Pu[j, sg + 1, 1, col] - pa1)
                            + tm2 * (Pu[j, sg + 1, 2, col] - pa2)
                        )
                        ddc = -(X + Y)
                        dDO[col] += wsm * ddc
                        if hard:
                            G[2 * nv + j * nd3 + p, col] = ddc
            w2 = cR * expO[j]
            sc = math.sqrt(w2)
            for col in range(nu):
                gO[col] += w2 * dDO[col]
                aw[col] = dDO[col] * sc
            for i in range(nu if gn else 0):
                for col in range(nu):
                    hess[i, col] += aw[i] * aw[col]
    if M > 0:
        for col in range(nu):
            grad[col] -= gO[col]
    if Wq > 0.0:  # exact gradient and Gauss-Newton curvature of the posture term
        for j in range(Np):
            for k in range(4):
                dqr = 2.0 * Wq * (q[j, k] - ref[j, 3 + k])
                for i in range(nu):
                    a = dq_du[j, k, i]
                    grad[i] += dqr * a
                    aw2 = 2.0 * Wq * a
                    for col in range(nu if gn else 0):
                        hess[i, col] += aw2 * dq_du[j, k, col]
    for j in range(Np):
        for k in range(4):
            for col in range(nu):
                G[4 * j + k, col] = -ddq_du[j, k, col]
                G[nv + 4 * j + k, col] = ddq_du[j, k, col]
                if has_qlim:
                    G[oq + 4 * j + k, col] = -dq_du[j, k, col]
                    G[oq + nv + 4 * j + k, col] = dq_du[j, k, col]
    if not gn:  # the exact Hessian in place of the Gauss-Newton one
        exact_hessian(
            q0, dq0, u, ref, waT, wa, wo, bo, wl, A, B, mode, Nc, cst, geo, q, dq_du, hess
        )
    return f


@njit(cache=True)
def outer_hessian(qj, refj, cst, geo, gq, Hq, scr):
    """The cost of one predicted posture ``qj`` (4,) [rad] (the tracking, obstacle and
    posture terms of :func:`evaluate` at reference row ``refj``), its gradient ``gq`` (4,)
    and its exact Hessian ``Hq`` (4, 4) in ``qj``; returns the cost. ``scr``: scratch of at
    least ``320 + 3 M`` entries (M obstacles).

    Second derivatives of the link points from the planar chain (``d² R_k / d q_m d q_n =
    -(R_k - R_(max(m,n)-1))`` and the like, the base rotation on top); the tracking term's
    ``φ'' n nᵀ + φ'/D (I - n nᵀ)`` in the end effector (``φ = cP e^D``) plus ``φ'/D e·∇²p``;
    each link-sphere distance ``d = |v|``, ``v = c - a - t (b - a)``, with ``∇²d =
    ∂vᵀ (I - n nᵀ) ∂v / |v| + n·∇²v`` (``t`` the closest point's parameter, its
    derivative where it is not clamped); the soft minimum's
    ``∇²D_O = Σ w ∇²d - κ (Σ w ∇d ∇dᵀ - ∇D_O ∇D_Oᵀ)``."""
    cP, eP0, cR, eO0 = cst[1], cst[2], cst[3], cst[4]
    delta2, kappa = cst[5], cst[6]
    Wq = cst[11] if refj.shape[0] >= 7 else 0.0
    M = (geo.shape[0] - 14) // 4
    oc = 14
    orr = oc + 3 * M
    c1, s1 = math.cos(qj[0]), math.sin(qj[0])
    R, o = _take(scr, 0, 4)
    Z, o = _take(scr, o, 4)
    pts_f, o = _take(scr, o, 12)
    Pq_f, o = _take(scr, o, 48)
    Pqq_f, o = _take(scr, o, 192)
    e, o = _take(scr, o, 3)
    pts = pts_f.reshape((4, 3))
    Pq = Pq_f.reshape((4, 3, 4))  # d point_k / d q_i
    Pqq = Pqq_f.reshape((4, 3, 4, 4))  # d² point_k / d q_i d q_l
    R[0] = 0.0
    Z[0] = 0.0
    phi = 0.0
    for k in range(3):
        phi += qj[1 + k]
        R[k + 1] = R[k] + geo[k] * math.cos(phi)
        Z[k + 1] = Z[k] + geo[k] * math.sin(phi)
    for k in range(4):
        pts[k, 0] = c1 * R[k]
        pts[k, 1] = s1 * R[k]
        pts[k, 2] = Z[k]
    for k in range(48):
        Pq_f[k] = 0.0
    for k in range(192):
        Pqq_f[k] = 0.0
    # q1 turns the arm plane; joint i = 2..4 moves the points beyond it in the plane:
    # d R_k = Z_(i-1) - Z_k, d Z_k = R_k - R_(i-1) (i counted from 1 here, points from 0)
    for k in range(1, 4):
        Pq[k, 0, 0] = -s1 * R[k]
        Pq[k, 1, 0] = c1 * R[k]
        Pqq[k, 0, 0, 0] = -c1 * R[k]
        Pqq[k, 1, 0, 0] = -s1 * R[k]
        for i in range(1, k + 1):
            dR = Z[i - 1] - Z[k]
            dZ = R[k] - R[i - 1]
            Pq[k, 0, i] = c1 * dR
            Pq[k, 1, i] = s1 * dR
            Pq[k, 2, i] = dZ
            Pqq[k, 0, 0, i] = -s1 * dR
            Pqq[k, 1, 0, i] = c1 * dR
            Pqq[k, 0, i, 0] = -s1 * dR
            Pqq[k, 1, i, 0] = c1 * dR
            for m in range(1, k + 1):
                mx = max(i, m)
                rr = R[k] - R[mx - 1]
                zz = Z[k] - Z[mx - 1]
                Pqq[k, 0, i, m] = -c1 * rr
                Pqq[k, 1, i, m] = -s1 * rr
                Pqq[k, 2, i, m] = -zz
    n2 = 0.0
    for k in range(3):
        e[k] = pts[3, k] - refj[k]
        n2 += e[k] * e[k]
    DP = math.sqrt(n2 + delta2)
    expP = math.exp(DP)
    f = cP * (expP - eP0)
    d1 = cP * expP  # φ' = φ''
    w1 = d1 / DP
    for i in range(4):
        acc = 0.0
        for c in range(3):
            acc += e[c] * Pq[3, c, i]
        gq[i] = w1 * acc
    # tracking curvature: Jᵀ (w1 I + (φ'' - w1) n nᵀ) J + w1 Σ_c e_c ∇² p_c
    for i in range(4):
        ni = 0.0
        for c in range(3):
            ni += e[c] * Pq[3, c, i]
        ni /= DP
        for m in range(i, 4):
            nm = 0.0
            jj = 0.0
            ec = 0.0
            for c in range(3):
                nm += e[c] * Pq[3, c, m]
                jj += Pq[3, c, i] * Pq[3, c, m]
                ec += e[c] * Pqq[3, c, i, m]
            nm /= DP
            v = w1 * jj + (d1 - w1) * ni * nm + w1 * ec
            Hq[i, m] = v
            Hq[m, i] = v
    if Wq > 0.0:
        for i in range(4):
            dqr = qj[i] - refj[3 + i]
            f += Wq * dqr * dqr
            gq[i] += 2.0 * Wq * dqr
            Hq[i, i] += 2.0 * Wq
    if M == 0:
        return f - cR * eO0
    nd3 = 3 * M
    dd, o = _take(scr, o, nd3)
    dv_f, o = _take(scr, o, 12)
    dt, o = _take(scr, o, 4)
    gd, o = _take(scr, o, 4)
    gO, o = _take(scr, o, 4)
    SH_f, o = _take(scr, o, 16)
    dv = dv_f.reshape((3, 4))
    SH = SH_f.reshape((4, 4))  # Σ w (∇²d - κ ∇d ∇dᵀ)
    dmin = np.inf
    for sg in range(3):
        for m in range(M):
            p = sg * M + m
            dd[p] = _segment_distance(pts, sg, m, geo)[0] - geo[orr + m]
            if dd[p] < dmin or dd[p] != dd[p]:  # NaN propagates, as in numpy
                dmin = dd[p]
    zs = 0.0
    for p in range(nd3):
        zs += math.exp(-kappa * (dd[p] - dmin))
    DOs = dmin - math.log(zs) / kappa
    expO = math.exp(-DOs)
    f += cR * (expO - eO0)
    for i in range(4):
        gO[i] = 0.0
        for m in range(4):
            SH[i, m] = 0.0
    for sg in range(3):
        for m in range(M):
            p = sg * M + m
            w = math.exp(-kappa * (dd[p] - dmin)) / zs
            if not w > 1e-15:  # a pair this far beyond the nearest adds nothing in double
                continue
            dist, t, inner, n0, n1, n2_, ab0, ab1, ab2, ac0, ac1, ac2 = _segment_distance(
                pts, sg, m, geo
            )
            dvs = max(dist, 1e-12)
            # d t (only where t is not clamped), then d v = -(d a + t (d b - d a)) - ab d t
            for i in range(4):
                if inner:
                    acc = -ab0 * Pq[sg, 0, i] + ac0 * (Pq[sg + 1, 0, i] - Pq[sg, 0, i])
                    acc += -ab1 * Pq[sg, 1, i] + ac1 * (Pq[sg + 1, 1, i] - Pq[sg, 1, i])
                    acc += -ab2 * Pq[sg, 2, i] + ac2 * (Pq[sg + 1, 2, i] - Pq[sg, 2, i])
                    dt[i] = acc * geo[3 + sg]
                else:
                    dt[i] = 0.0
            for i in range(4):
                for c in range(3):
                    da = Pq[sg, c, i]
                    abc = ab0 if c == 0 else (ab1 if c == 1 else ab2)
                    dv[c, i] = -(da + t * (Pq[sg + 1, c, i] - da)) - abc * dt[i]
                gd[i] = n0 * dv[0, i] + n1 * dv[1, i] + n2_ * dv[2, i]
                gO[i] += w * gd[i]
            # ∇²d = ∂vᵀ (I - n nᵀ) ∂v / |v| + n·∇²v
            for i in range(4):
                nbi = 0.0
                for c in range(3):
                    nc = n0 if c == 0 else (n1 if c == 1 else n2_)
                    nbi += nc * (Pq[sg + 1, c, i] - Pq[sg, c, i])
                for l in range(i, 4):
                    nbl = 0.0
                    vv = 0.0
                    nv2 = 0.0
                    for c in range(3):
                        nc = n0 if c == 0 else (n1 if c == 1 else n2_)
                        nbl += nc * (Pq[sg + 1, c, l] - Pq[sg, c, l])
                        vv += dv[c, i] * dv[c, l]
                        a2 = Pqq[sg, c, i, l]
                        nv2 -= nc * (a2 + t * (Pqq[sg + 1, c, i, l] - a2))
                    h = (vv - gd[i] * gd[l]) / dvs + nv2 - dt[i] * nbl - nbi * dt[l]
                    SH[i, l] += w * (h - kappa * gd[i] * gd[l])
    w2 = cR * expO
    for i in range(4):
        gq[i] -= w2 * gO[i]
    # ∇²f_O = cR e^(-D_O) (∇D_O ∇D_Oᵀ - ∇²D_O), ∇²D_O = Σ w ∇²d - κ (Σ w ∇d ∇dᵀ - ∇D_O ∇D_Oᵀ)
    for i in range(4):
        for l in range(i, 4):
            v = w2 * (gO[i] * gO[l] - SH[i, l] - kappa * gO[i] * gO[l])
            Hq[i, l] += v
            if l != i:
                Hq[l, i] += v
    return f


@njit(cache=True)
def _segment_distance(pts, sg, m, geo):
    """Distance from obstacle centre ``m`` to link segment ``sg`` (points ``sg``, ``sg +
    1`` of ``pts``): ``(|v|, t, t not clamped, n (3), ab (3), ac (3))`` with the closest
    point ``a + t (b - a)``, ``v`` from it to the centre and ``n = v / |v|``."""
    oc = 14
    ab0 = pts[sg + 1, 0] - pts[sg, 0]
    ab1 = pts[sg + 1, 1] - pts[sg, 1]
    ab2 = pts[sg + 1, 2] - pts[sg, 2]
    ac0 = geo[oc + 3 * m] - pts[sg, 0]
    ac1 = geo[oc + 3 * m + 1] - pts[sg, 1]
    ac2 = geo[oc + 3 * m + 2] - pts[sg, 2]
    t_raw = (ac0 * ab0 + ac1 * ab1 + ac2 * ab2) * geo[3 + sg]
    t = min(max(t_raw, 0.0), 1.0)
    v0, v1, v2 = ac0 - t * ab0, ac1 - t * ab1, ac2 - t * ab2
    dist = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    dv = max(dist, 1e-12)
    return (dist, t, 0.0 < t_raw < 1.0, v0 / dv, v1 / dv, v2 / dv, ab0, ab1, ab2, ac0, ac1, ac2)


@njit(cache=True)
def exact_hessian(q0, dq0, u, ref, waT, wa, wo, bo, wl, A, B, mode, Nc, cst, geo, q, dq_du, hess):
    """The exact Hessian of the cost w.r.t. the inputs ``u`` (4 Nc,) into ``hess``, given the
    rollout ``q`` (Np, 4) and its Jacobian ``dq_du`` (Np, 4, 4 Nc) at ``u``.

    The cost is a sum of functions ``f_j(q_j)`` of the predicted postures, so

        ∇²f = Σ_j Q_jᵀ ∇²f_j Q_j + Σ_j Σ_r c_jr ∇²y_jr,     Q_j = d q_j / d u,

    the outer curvature through the rollout's Jacobian, plus the rollout's own: the
    second derivatives of the nets' outputs ``y_j`` at step j weighted by the adjoint
    ``c_j = d f / d y_j`` (a backward pass over the state update ``s' = A s + B y``). For
    the tanh layer ``y = wo tanh(wa x) + ...`` with ``x = [s_j, V_j, 1]``,
    ``Σ_r c_r ∇²_x y_r = waᵀ diag((woᵀ c) ⊙ tanh'') wa``, carried to ``u`` by
    ``d x_j / d u``; ``∇²f_j`` (4 x 4) from :func:`outer_hessian`. All of it analytic.
    Not positive semidefinite in general: the SQP takes its eigenvalues' magnitudes, floored."""
    Np = ref.shape[0]
    nu = 4 * Nc
    simple, vel = mode[0] != 0, mode[1] != 0
    nh = wa.shape[0]
    Hn = nh // 4
    no = wo.shape[0]
    Ts = cst[0]
    for i in range(nu):
        for k in range(nu):
            hess[i, k] = 0.0
    # outer part: gradient and exact curvature of each f_j in q_j
    gq = np.empty((Np, 4))
    Hq = np.empty((4, 4))
    QH = np.empty((4, nu))
    scr = np.empty(320 + 3 * ((geo.shape[0] - 14) // 4))
    for j in range(Np):
        outer_hessian(q[j], ref[j], cst, geo, gq[j], Hq, scr)
        nj = 4 * (min(j, Nc - 1) + 1)
        for a in range(4):
            for col in range(nj):
                v = 0.0
                for b in range(4):
                    v += Hq[a, b] * dq_du[j, b, col]
                QH[a, col] = v
        for i in range(nj):
            for col in range(nj):
                v = 0.0
                for a in range(4):
                    v += dq_du[j, a, i] * QH[a, col]
                hess[i, col] += v
    # the rollout's curvature: forward pass keeping each step's activations and d x_j / d u
    acts = np.empty((Np, nh))
    Tx = np.zeros((Np, 12, nu))  # d [s_j, V_j] / d u
    T = np.zeros((8, nu))
    Tn = np.empty((8, nu))
    Dy = np.empty((no, nu))
    s = np.empty(8)
    sn = np.empty(8)
    x = np.empty(13)
    y = np.empty(no)
    r = np.empty(12)
    Gs = np.empty((Np, no, 8))  # d y_j / d s_j
    for k in range(4):
        s[k] = q0[k]
        s[4 + k] = dq0[k] if vel else dq0[k] * Ts
    x[12] = 1.0
    for j in range(Np):
        hj = j if j < Nc else Nc - 1
        nj = 4 * (hj + 1)  # causality: step j depends on the inputs held up to it
        for k in range(8):
            x[k] = s[k]
            for col in range(nj):
                Tx[j, k, col] = T[k, col]
        for k in range(4):
            x[8 + k] = u[4 * hj + k]
            Tx[j, 8 + k, 4 * hj + k] = 1.0
        for hh in range(nh):
            acc = 0.0
            for k in range(13):
                acc += waT[k, hh] * x[k]
            acts[j, hh] = math.tanh(acc)
        for oo in range(no):
            b0 = (oo % 4) * Hn
            acc = bo[oo]
            for hh in range(Hn):
                acc += wo[oo, hh] * acts[j, b0 + hh]
            for k in range(13):
                acc += wl[oo, k] * x[k]
            y[oo] = acc
            for k in range(12):
                r[k] = wl[oo, k]
            for hh in range(Hn):
                a_ = acts[j, b0 + hh]
                w = wo[oo, hh] * (1.0 - a_ * a_)
                for k in range(12):
                    r[k] += w * wa[b0 + hh, k]
            for k in range(8):
                Gs[j, oo, k] = r[k]
            for col in range(nj):
                acc = 0.0
                for k in range(12):
                    acc += r[k] * Tx[j, k, col]
                Dy[oo, col] = acc
        if simple:
            for k in range(4):
                s[k] += y[k]
                s[4 + k] = y[k]
                for col in range(nj):
                    T[k, col] += Dy[k, col]
                    T[4 + k, col] = Dy[k, col]
        else:
            for k in range(8):
                acc = 0.0
                for m in range(8):
                    acc += A[k, m] * s[m]
                for m in range(no):
                    acc += B[k, m] * y[m]
                sn[k] = acc
                for col in range(nj):
                    acc = 0.0
                    for m in range(8):
                        acc += A[k, m] * T[m, col]
                    for m in range(no):
                        acc += B[k, m] * Dy[m, col]
                    Tn[k, col] = acc
            for k in range(8):
                s[k] = sn[k]
                for col in range(nj):
                    T[k, col] = Tn[k, col]
    # backward: mu = d f / d s_(j+1) (all later steps), c = d f / d y_j = Bᵀ mu
    mu = np.zeros(8)
    mu2 = np.empty(8)
    c = np.empty(no)
    wv = np.empty(nh)
    K = np.empty((12, 12))
    KT = np.empty((12, nu))
    Pm = np.empty((nh, nu))
    for j in range(Np - 1, -1, -1):
        nj = 4 * (min(j, Nc - 1) + 1)
        for k in range(4):
            mu[k] += gq[j, k]
        for oo in range(no):
            acc = 0.0
            for k in range(8):
                acc += B[k, oo] * mu[k]
            c[oo] = acc
        for hh in range(nh):
            wv[hh] = 0.0
        for oo in range(no):
            b0 = (oo % 4) * Hn
            for hh in range(Hn):
                wv[b0 + hh] += wo[oo, hh] * c[oo]
        for hh in range(nh):
            a_ = acts[j, hh]
            wv[hh] *= -2.0 * a_ * (1.0 - a_ * a_)  # tanh''
        if nh * nj * (12 + nj) < nh * 144 + 12 * nj * (12 + nj):
            # few free inputs: P = wa d x_j / d u (nh x nj), then Pᵀ diag(w) P
            for hh in range(nh):
                for col in range(nj):
                    acc = 0.0
                    for k in range(12):
                        acc += wa[hh, k] * Tx[j, k, col]
                    Pm[hh, col] = acc
            for hh in range(nh):
                w = wv[hh]
                for i in range(nj):
                    wp = w * Pm[hh, i]
                    for col in range(nj):
                        hess[i, col] += wp * Pm[hh, col]
        else:
            # K = waᵀ diag(w) wa (12 x 12), then (d x_j / d u)ᵀ K (d x_j / d u)
            for k in range(12):
                for l in range(12):
                    K[k, l] = 0.0
            for hh in range(nh):  # rank-one updates along contiguous rows
                for k in range(12):
                    wk = wa[hh, k] * wv[hh]
                    for l in range(12):
                        K[k, l] += wk * wa[hh, l]
            for k in range(12):
                for col in range(nj):
                    acc = 0.0
                    for l in range(12):
                        acc += K[k, l] * Tx[j, l, col]
                    KT[k, col] = acc
            for i in range(nj):
                for col in range(nj):
                    acc = 0.0
                    for k in range(12):
                        acc += Tx[j, k, i] * KT[k, col]
                    hess[i, col] += acc
        # mu_j = Aᵀ mu + (d y_j / d s_j)ᵀ c
        for k in range(8):
            acc = 0.0
            for m in range(8):
                acc += A[m, k] * mu[m]
            for oo in range(no):
                acc += Gs[j, oo, k] * c[oo]
            mu2[k] = acc
        for k in range(8):
            mu[k] = mu2[k]


@njit(cache=True)
def _hidden(W1, b1, U, dz, x, i, h, c):
    """h = tanh(W1[i] x + b1[i] + U[i] dz), c = 1 - h² (the net at the context z + dz)."""
    nh, n_in = W1.shape[1], W1.shape[2]
    k = U.shape[2]
    for r in range(nh):
        acc = 0.0
        for m in range(n_in):
            acc += W1[i, r, m] * x[i, m]
        acc += b1[i, r]
        for m in range(k):
            acc += U[i, r, m] * dz[m]
        h[r] = math.tanh(acc)
        c[r] = 1.0 - h[r] * h[r]


@njit(cache=True)
def _output(W2, b2, lin, x, i, o, h):
    """Output ``o`` of net ``i`` from its hidden activations ``h``: W2 h + b2 + lin x."""
    acc = 0.0
    for r in range(h.shape[0]):
        acc += W2[i, o, r] * h[r]
    acc += b2[i, o]
    for q in range(x.shape[1]):
        acc += lin[i, o, q] * x[i, q]
    return acc


@njit(cache=True)
def _context_slope(W2, U, c, i, o, a):
    """d (output ``o`` of net ``i``) / d (its context ``a``), with ``c = 1 - h²``."""
    s = 0.0
    for r in range(c.shape[0]):
        s += W2[i, o, r] * c[r] * U[i, r, a]
    return s


@njit(cache=True)
def _store_cov(Pn, P, i, good, p0, sym):
    """Store the new covariance ``Pn`` (n, n) as ``P[i]`` if ``good`` and it is finite with a
    positive diagonal: trace capped at ``p0 * n``, symmetrised with ``sym``; else restart
    ``P[i] = p0 * I``. Returns whether it was stored."""
    n = Pn.shape[0]
    tr = 0.0
    for a in range(n):
        if not (Pn[a, a] > 0.0):
            good = False
        tr += Pn[a, a]
        for b in range(n):
            if not math.isfinite(Pn[a, b]):
                good = False
    if not good:
        for a in range(n):
            for b in range(n):
                P[i, a, b] = p0 if a == b else 0.0
        return False
    f = 1.0
    if tr > p0 * n:
        f = p0 * n / tr
    for a in range(n):
        for b in range(n):
            v = 0.5 * (Pn[a, b] + Pn[b, a]) if sym else Pn[a, b]
            P[i, a, b] = v * f
    return True


@njit(cache=True)
def recursive_update(x, t, W1, b1, U, W2, b2, lin, z, Pz, Pr, cst, flags, ok):
    """One ``context`` (+ ``rls`` residual) or ``rls`` step of the online learner
    (:mod:`nmpc.controller.learner`) on the newest sample, for one-hidden-layer nets, all
    arrays updated in place.

    ``x`` (4, n_in), ``t`` (4, no) the normalised sample; ``W1`` (4, H, n_in), ``b1`` (4, H)
    (the context folded in), ``U`` (4, H, k), ``W2`` (4, no, H), ``b2`` (4, no), ``lin``
    (4, no, n_in); ``z`` (4, k) and ``Pz`` (4, k, k) the context filter; ``Pr`` (4, m, m)
    with ``m = H + 1 + n_in`` the covariance of the rls step. ``cst``: ``[R, Q, bound,
    iterations, lambda, p0_context, p0_rls]``; ``flags`` int64: ``[do_context, do_rls,
    symmetrise]``. ``ok`` (2, 4) bool out: which nets took each step (the others keep their
    weights, their covariance restarts at ``p0 * I``). no is 1 or 2. The arithmetic is that
    of the numpy rules (``ekf_step``, ``rls_step`` and the learner's guards).
    """
    R, Q, bound = cst[0], cst[1], cst[2]
    iters = int(cst[3])
    lam, pz0, pr0 = cst[4], cst[5], cst[6]
    do_ctx, do_rls, sym = flags[0] != 0, flags[1] != 0, flags[2] != 0
    nh, n_in = W1.shape[1], W1.shape[2]
    no = W2.shape[1]
    k = U.shape[2]
    m = nh + 1 + n_in
    h = np.empty(nh)
    c = np.empty(nh)
    dz = np.zeros(k)
    zero = np.zeros(k)
    Hz = np.empty((no, k))
    PHt = np.empty((k, no))
    Kg = np.empty((k, no))
    e = np.empty(no)
    y = np.empty(no)
    zn = np.empty(k)
    Pn = np.empty((k, k))
    phi = np.empty(m)
    Pphi = np.empty(m)
    kk = np.empty(m)
    theta = np.empty((no, m))
    Prn = np.empty((m, m))
    for i in range(4):
        ok[0, i] = True
        ok[1, i] = True
        if do_ctx:
            # iterated EKF on z (context_iterations Gauss-Newton relinearisations)
            for a in range(k):
                dz[a] = 0.0
            finite = True
            for _ in range(iters):
                _hidden(W1, b1, U, dz, x, i, h, c)
                for o in range(no):
                    y[o] = _output(W2, b2, lin, x, i, o, h)
                    for a in range(k):
                        Hz[o, a] = _context_slope(W2, U, c, i, o, a)
                    # innovation linearised at z + dz: t - y - H (z - (z + dz))
                    lin_e = 0.0
                    for a in range(k):
                        lin_e += Hz[o, a] * dz[a]
                    e[o] = t[i, o] - y[o] + lin_e
                for a in range(k):
                    for o in range(no):
                        s = 0.0
                        for b in range(k):
                            s += Pz[i, a, b] * Hz[o, b]
                        PHt[a, o] = s
                if no == 1:
                    S = R
                    for a in range(k):
                        S += Hz[0, a] * PHt[a, 0]
                    for a in range(k):
                        Kg[a, 0] = PHt[a, 0] / S
                else:
                    s00, s01, s10, s11 = R, 0.0, 0.0, R
                    for a in range(k):
                        s00 += Hz[0, a] * PHt[a, 0]
                        s01 += Hz[0, a] * PHt[a, 1]
                        s10 += Hz[1, a] * PHt[a, 0]
                        s11 += Hz[1, a] * PHt[a, 1]
                    det = s00 * s11 - s01 * s10
                    for a in range(k):  # K = P H^T S^-1
                        Kg[a, 0] = (PHt[a, 0] * s11 - PHt[a, 1] * s10) / det
                        Kg[a, 1] = (PHt[a, 1] * s00 - PHt[a, 0] * s01) / det
                for a in range(k):
                    s = z[i, a]
                    for o in range(no):
                        s += Kg[a, o] * e[o]
                    zn[a] = s
                for a in range(k):
                    for b in range(k):
                        s = 0.0
                        for o in range(no):
                            s += Kg[a, o] * PHt[b, o]
                        Pn[a, b] = Pz[i, a, b] - s
                    Pn[a, a] += Q
                for a in range(k):
                    if not math.isfinite(zn[a]):
                        finite = False
                if not finite:
                    break
                for a in range(k):
                    dz[a] = min(max(zn[a], -bound), bound) - z[i, a]
            good = _store_cov(Pn, Pz, i, finite, pz0, sym)
            ok[0, i] = good
            if good:
                for r in range(nh):  # fold the context step into the first-layer biases
                    s = 0.0
                    for a in range(k):
                        s += U[i, r, a] * dz[a]
                    b1[i, r] += s
                for a in range(k):
                    z[i, a] += dz[a]
        if do_rls:
            _hidden(W1, b1, U, zero, x, i, h, c)
            for r in range(nh):
                phi[r] = h[r]
            phi[nh] = 1.0
            for q in range(n_in):
                phi[nh + 1 + q] = x[i, q]
            for o in range(no):
                for r in range(nh):
                    theta[o, r] = W2[i, o, r]
                theta[o, nh] = b2[i, o]
                for q in range(n_in):
                    theta[o, nh + 1 + q] = lin[i, o, q]
            den = lam
            for a in range(m):
                s = 0.0
                for b in range(m):
                    s += Pr[i, a, b] * phi[b]
                Pphi[a] = s
                den += phi[a] * s
            for a in range(m):
                kk[a] = Pphi[a] / den
            good = True
            for o in range(no):
                s = 0.0
                for a in range(m):
                    s += theta[o, a] * phi[a]
                eo = t[i, o] - s
                for a in range(m):
                    theta[o, a] += eo * kk[a]
                    if not math.isfinite(theta[o, a]):
                        good = False
            for a in range(m):
                for b in range(m):
                    Prn[a, b] = (Pr[i, a, b] - kk[a] * Pphi[b]) / lam
            good = _store_cov(Prn, Pr, i, good, pr0, True)
            ok[1, i] = good
            if good:
                for o in range(no):
                    for r in range(nh):
                        W2[i, o, r] = theta[o, r]
                    b2[i, o] = theta[o, nh]
                    for q in range(n_in):
                        lin[i, o, q] = theta[o, nh + 1 + q]


@njit(cache=True)
def shared_context_update(x, t, W1, b1, U, A, W2, b2, lin, z, s, s_lin, P, cst):
    """The ``context`` step with one context ``s`` (ks,) shared by the four nets
    (``z_i = A[i] s``): one extended-Kalman step observed through all ``4 no`` outputs at
    once (``iterations`` Gauss-Newton relinearisations of that one-sample MAP problem: an
    iterated EKF), for one-hidden-layer nets, arrays updated in place.

    ``x``, ``t``, ``W1``, ``b1`` (the context folded in), ``U``, ``W2``, ``b2``, ``lin`` as in
    :func:`recursive_update`; ``A`` (4, k, ks) the context map, ``z`` (4, k) the nets'
    contexts, ``s_lin`` (ks,) where the first relinearisation is taken (``s`` itself for the
    plain EKF; the context search's grid point after a change), ``P`` (ks, ks) the
    covariance of ``s``. ``cst``: ``[R, Q, bound, p0, iterations]``.
    Returns whether the step was taken; if not, the weights and ``s`` stay and ``P``
    restarts at ``p0 * I``. The arithmetic is that of the learner's numpy stage
    (``ekf_step``, the trace cap at ``p0 ks``, symmetrised, ``s`` clipped to the bound).
    """
    R, Q, bound, p0 = cst[0], cst[1], cst[2], cst[3]
    n_it = max(int(cst[4]), 1)
    nh = W1.shape[1]
    no = W2.shape[1]
    k = U.shape[2]
    ks = A.shape[2]
    M = 4 * no
    h = np.empty(nh)
    c = np.empty(nh)
    dz = np.zeros(k)
    e = np.empty(M)
    s_it = s_lin.copy()
    sn = s.copy()
    Pn = P.copy()
    for _ in range(n_it):  # Gauss-Newton relinearisations at s_it (1: the plain EKF)
        Hs = np.zeros((M, ks))
        for i in range(4):
            for a in range(k):  # the net's context offset from its folded z_i = A_i s
                acc = 0.0
                for col in range(ks):
                    acc += A[i, a, col] * (s_it[col] - s[col])
                dz[a] = acc
            _hidden(W1, b1, U, dz, x, i, h, c)
            for o in range(no):
                e[i * no + o] = t[i, o] - _output(W2, b2, lin, x, i, o, h)
                for a in range(k):
                    ha = _context_slope(W2, U, c, i, o, a)
                    for col in range(ks):
                        Hs[i * no + o, col] += ha * A[i, a, col]
        e_lin = e - Hs @ (s - s_it)  # the innovation linearised at s_it
        PHt = P @ Hs.T  # (ks, M)
        S = Hs @ PHt
        for a in range(M):
            S[a, a] += R
        K = np.linalg.solve(S, PHt.T).T  # P H^T S^-1, (ks, M)
        sn = s + K @ e_lin
        Pn = P - K @ PHt.T
        if not np.isfinite(sn).all():
            break
        for a in range(ks):
            s_it[a] = min(max(sn[a], -bound), bound)
    good = True
    tr = 0.0
    for a in range(ks):
        Pn[a, a] += Q
        if not (math.isfinite(sn[a]) and Pn[a, a] > 0.0):
            good = False
        tr += Pn[a, a]
        for b in range(ks):
            if not math.isfinite(Pn[a, b]):
                good = False
    if not good:
        for a in range(ks):
            for b in range(ks):
                P[a, b] = p0 if a == b else 0.0
        return False
    f = 1.0
    if tr > p0 * ks:
        f = p0 * ks / tr
    for a in range(ks):
        for b in range(ks):
            P[a, b] = 0.5 * (Pn[a, b] * f + Pn[b, a] * f)
    for a in range(ks):
        s[a] = min(max(sn[a], -bound), bound)
    for i in range(4):  # the nets' contexts z_i = A_i s, folded into the first-layer biases
        for a in range(k):
            zi = 0.0
            for col in range(ks):
                zi += A[i, a, col] * s[col]
            dz[a] = zi - z[i, a]
            z[i, a] = zi
        for r in range(nh):
            acc = 0.0
            for a in range(k):
                acc += U[i, r, a] * dz[a]
            b1[i, r] += acc
    return True
