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
* ``cst`` float64: ``[Ts, cP, eP0, cR, eO0, delta², kappa, dq_max, d_min, hard, has_qlim]``.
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

__all__ = ["evaluate", "rollout", "work_size"]


def work_size(Np: int, Nc: int, M: int, nh: int, no: int) -> int:
    """Length of the float64 scratch buffer ``work`` of :func:`rollout` and :func:`evaluate`."""
    nu, n3 = 4 * Nc, max(3 * M, 1)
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
    ``wa`` transposed (13, 4 H), contiguous; ``work``: see :func:`work_size`."""
    simple, vel = mode[0] != 0, mode[1] != 0
    nu = 4 * Nc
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
    with ``jac``) at ``u``; fills the output arrays and returns the cost ``f``."""
    Np = ref.shape[0]
    nu = 4 * Nc
    Ts, cP, eP0, cR, eO0 = cst[0], cst[1], cst[2], cst[3], cst[4]
    delta2, kappa, dq_max, d_min = cst[5], cst[6], cst[7], cst[8]
    hard, has_qlim = cst[9] != 0.0, cst[10] != 0.0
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
        for k in range(3):
            for col in range(nu):
                aw[col] = Pu[j, 3, k, col] * sa
            for i in range(nu):
                for col in range(nu):
                    hess[i, col] += aw[i] * aw[col]
        for i in range(nu):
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
            for i in range(nu):
                for col in range(nu):
                    hess[i, col] += aw[i] * aw[col]
    if M > 0:
        for col in range(nu):
            grad[col] -= gO[col]
    for j in range(Np):
        for k in range(4):
            for col in range(nu):
                G[4 * j + k, col] = -ddq_du[j, k, col]
                G[nv + 4 * j + k, col] = ddq_du[j, k, col]
                if has_qlim:
                    G[oq + 4 * j + k, col] = -dq_du[j, k, col]
                    G[oq + nv + 4 * j + k, col] = dq_du[j, k, col]
    return f
