"""The NMPC cost (paper eq. 10) and constraints (eq. 12-13, hard clearance),
evaluated on predicted postures, with analytic gradients through the
predictor's Jacobians.

For each predicted step j = 1..Np, with end-effector ``ee_j`` and reference
``r_j`` (the moving reference point at t_{k+j}):

    D_P = sqrt(|ee_j - r_j|² + δ²)                       (smooth norm, δ = smooth_delta)
    D_O = softmin_κ over links×obstacles of the capsule surface distances
    J   = Σ_j  Q (e^{D_P} - e^{D_Pmin}) / (e^{D_Pmax} - e^{D_Pmin})
             + R (e^{-D_O} - e^{-D_Omax}) / (e^{-D_Omin} - e^{-D_Omax})

``softmin_κ(d) = -log Σ exp(-κ d) / κ`` (κ = ``softmin_sharpness`` [1/m]) lies at most
``log(n)/κ`` below the true minimum, so the cost is smooth and conservative; the
reported ``D_O`` is the true minimum. Constraints, as ``g(u) >= 0``:
``dq_max ∓ dq_j`` for every predicted joint velocity (eq. 13) and, with
``hard_clearance``, ``d_{j,link,obstacle} - min_clearance`` for every pair (the
exact minimum is >= the bound iff every pair is). The voltage bounds (eq. 12)
are simple bounds handled by the solver.

The derivatives are taken w.r.t. the solver's decision vector ``u`` through
``dq_du`` (Np, 4, nu) and ``ddq_du`` (Np, 4, nu); the Hessian returned is the
generalised Gauss-Newton one (exact curvature of the outer functions, positive
semidefinite; for the tracking norm a reweighted least-squares majoriser, see
:meth:`NmpcCost.evaluate`), which the SQP uses.

:meth:`NmpcCost.fused` returns the compiled equivalent of a predictor rollout
followed by :meth:`NmpcCost.evaluate` (:mod:`nmpc.controller._kernels`) for
one-hidden-layer :class:`~nmpc.controller.fastpred.FastPredictor` nets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from nmpc import NmpcError
from nmpc.controller import fastpred
from nmpc.controller.geometry import Arm, Spheres

if TYPE_CHECKING:
    from nmpc.controller.predictors import Predictor
    from nmpc.workflows.schema import ControllerConfig

__all__ = ["CostEval", "NmpcCost", "hold_matrix"]


@dataclass
class CostEval:
    """One evaluation: cost ``f`` [-], constraints ``g`` (ng,) (feasible when >= 0),
    per-step true ``D_P`` (Np,) [m] and true min ``D_O`` (Np,) [m]; with derivatives,
    ``grad`` (nu,), Gauss-Newton ``hess`` (nu, nu) and ``jac_g`` (ng, nu)."""

    f: float
    g: np.ndarray
    D_P: np.ndarray
    D_O: np.ndarray
    grad: np.ndarray | None = None
    hess: np.ndarray | None = None
    jac_g: np.ndarray | None = None

    def derivatives(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(grad, hess, jac_g)``; a :class:`~nmpc.NmpcError` if evaluated without them."""
        if self.grad is None or self.hess is None or self.jac_g is None:
            raise NmpcError("cost evaluated without derivatives")
        return self.grad, self.hess, self.jac_g


def hold_matrix(hold: np.ndarray, nu: int) -> np.ndarray:
    """``d V / d u`` (4 Np, nu) of the held inputs ``V = u.reshape(-1, 4)[hold]``."""
    Mh = np.zeros((4 * len(hold), nu))
    for j, l in enumerate(hold):
        Mh[4 * j : 4 * j + 4, 4 * l : 4 * l + 4] = np.eye(4)
    return Mh


class NmpcCost:
    """Cost eq. 10 and constraints of the NMPC for fixed weights, arm and obstacles.

    ``cfg`` is a :class:`~nmpc.workflows.schema.ControllerConfig` (Q, R, ranges,
    ``smooth_delta``, ``softmin_sharpness``, ``hard_clearance``, ``min_clearance``,
    ``dq_max_deg_s``).
    """

    def __init__(self, cfg: ControllerConfig, arm: Arm, obstacles: Spheres):
        self.cfg = cfg
        self.arm = arm
        self.obstacles = obstacles
        c = cfg
        self._cP = c.Q / (math.exp(c.DP_max) - math.exp(c.DP_min))
        self._eP0 = math.exp(c.DP_min)
        self._cR = c.R / (math.exp(-c.DO_min) - math.exp(-c.DO_max))
        self._eO0 = math.exp(-c.DO_max)
        self._delta2 = float(c.smooth_delta) ** 2
        self._kappa = float(c.softmin_sharpness)
        self._dq_max = math.radians(c.dq_max_deg_s)
        self._dq_max0 = self._dq_max
        self._hard = bool(c.hard_clearance) and len(obstacles) > 0
        self._dmin = float(c.min_clearance)
        self._dmin0 = self._dmin
        self._Wq = float(c.posture_weight)
        self._exact = c.sqp_hessian == "exact"
        if not (self._kappa > 0):
            raise NmpcError("softmin_sharpness must be positive")
        self._L = arm.lengths
        L2 = self._L**2
        self._inv_L2 = np.divide(1.0, L2, out=np.zeros(3), where=L2 > 1e-24)
        self._centers = obstacles.centers
        self._rr = obstacles.radii + arm.link_radius
        # optional joint-position bounds (paper eq. 9's state bounds): the region where
        # the prediction model is valid; rows q_max - q >= 0 and q - q_min >= 0
        qmin, qmax = cfg.q_min_deg, cfg.q_max_deg
        self._q_lim = None
        if qmin is not None and qmax is not None:
            self._q_lim = (
                np.radians(np.asarray(qmin, dtype=float)),
                np.radians(np.asarray(qmax, dtype=float)),
            )

        self._q_lim0 = self._q_lim
        self._joint_margin = np.zeros(4)
        self._fused_ws: dict[tuple, tuple] = {}  # scratch of fused() per shape

    @property
    def clearance_bound(self) -> float:
        """The hard clearance bound in force: ``min_clearance`` + the margin [m]."""
        return self._dmin

    def set_clearance_margin(self, margin_m: float) -> None:
        """Ask ``min_clearance + margin_m`` [m] of the predicted links from the next
        evaluation on (the NMPC's safety tube); ``margin_m >= 0``."""
        if not (math.isfinite(margin_m) and margin_m >= 0.0):
            raise NmpcError(f"clearance margin must be finite and >= 0, got {margin_m}")
        self._dmin = self._dmin0 + float(margin_m)
        for key, val in self._fused_ws.items():
            if key[0] == "consts":
                val[0][8] = self._dmin  # the compiled evaluation reads the bound from cst[8]

    @property
    def velocity_margin(self) -> float:
        """The lowering of the joint-velocity bound in force [rad/s]."""
        return self._dq_max0 - self._dq_max

    def set_velocity_margin(self, margin: float) -> None:
        """Ask the predicted joint velocities to stay ``margin`` [rad/s] (>= 0) under
        ``dq_max_deg_s`` from the next evaluation on (the NMPC's velocity tube); the margin
        is capped at half the bound."""
        if not (math.isfinite(margin) and margin >= 0.0):
            raise NmpcError(f"velocity margin must be finite and >= 0, got {margin}")
        self._dq_max = self._dq_max0 - min(float(margin), 0.5 * self._dq_max0)
        for key, val in self._fused_ws.items():
            if key[0] == "consts":
                val[0][7] = self._dq_max  # the compiled evaluation reads the bound from cst[7]

    @property
    def joint_margin(self) -> np.ndarray:
        """The tightening of each joint's position bounds in force (4,) [rad]."""
        return self._joint_margin.copy()

    @property
    def joint_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The joint-position bounds in force ``(q_lo, q_hi)`` (4,) [rad], or None (unbounded)."""
        return None if self._q_lim is None else (self._q_lim[0].copy(), self._q_lim[1].copy())

    def set_joint_margin(self, margin_rad: np.ndarray) -> None:
        """Ask the predictions to stay ``margin_rad`` (4,) [rad] (>= 0) inside the joint-position
        bounds from the next evaluation on (the NMPC's joint-limit tube). Each margin is capped
        at 45 % of its joint's range so that the bounds keep a feasible interval; without
        joint bounds this is a no-op."""
        m = np.asarray(margin_rad, dtype=float).reshape(4)
        if not (np.all(np.isfinite(m)) and np.all(m >= 0.0)):
            raise NmpcError(f"joint margins must be finite and >= 0, got {m.tolist()}")
        if self._q_lim0 is None:
            return
        lo0, hi0 = self._q_lim0
        m = np.minimum(m, 0.45 * (hi0 - lo0))
        self._joint_margin = m
        self._q_lim = (lo0 + m, hi0 - m)
        for key, val in self._fused_ws.items():
            if key[0] == "consts":  # the compiled evaluation reads the bounds from geo[6:14]
                val[1][6:10] = self._q_lim[0]
                val[1][10:14] = self._q_lim[1]

    def kernel_setup(self, predictor: Predictor):
        """``(kernels, cst, geo)`` of the compiled evaluation for ``predictor`` (the module
        :mod:`nmpc.controller._kernels` and the packed constants it reads; see there), or
        None (not a one-hidden-layer :class:`~nmpc.controller.fastpred.FastPredictor`, or
        numba unavailable). The constants are this cost's own arrays: the safety tube's
        margins reach them in place."""
        if not isinstance(predictor, fastpred.FastPredictor) or predictor.kernel_params is None:
            return None
        k = fastpred._kernels()
        if k is None:
            return None
        Ts = float(predictor.Ts)
        consts = self._fused_ws.get(("consts", Ts))
        if consts is None:
            cst = np.array(
                [
                    Ts,
                    self._cP,
                    self._eP0,
                    self._cR,
                    self._eO0,
                    self._delta2,
                    self._kappa,
                    self._dq_max,
                    self._dmin,
                    float(self._hard),
                    float(self._q_lim is not None),
                    self._Wq,
                    float(self._exact),
                ]
            )
            q_lo, q_hi = self._q_lim if self._q_lim is not None else (np.zeros(4), np.zeros(4))
            geo = np.concatenate(
                [self._L, self._inv_L2, q_lo, q_hi, self._centers.reshape(-1), self._rr]
            )
            consts = self._fused_ws[("consts", Ts)] = (
                cst,
                np.ascontiguousarray(geo, dtype=np.float64),
            )
        return (k, *consts)

    def fused(self, predictor: Predictor, Nc: int):
        """A compiled ``evaluate(q0, dq0, ref, u, jac) -> (CostEval, q, dq)`` for ``predictor``,
        or None (not a one-hidden-layer :class:`~nmpc.controller.fastpred.FastPredictor`, or
        numba unavailable).

        It equals ``predictor.rollout(_jac)`` on the inputs ``V(k+j) = u[min(j, Nc-1)]``
        followed by :meth:`evaluate` with the Jacobians mapped to ``u`` (4 Nc,), to rounding.
        The predictor's current weights are read at every call. ``q0``, ``dq0`` (4,) [rad,
        rad/s], ``ref`` (Np, 3) [m]; the returned arrays are new at every call.
        """
        setup = self.kernel_setup(predictor)
        if setup is None:
            return None
        k, cst, geo = setup
        assert isinstance(predictor, fastpred.FastPredictor)  # kernel_setup checked it
        Nc = int(Nc)
        M = len(self.obstacles)
        cache = self._fused_ws
        ng_of = self.n_constraints
        empty = np.empty
        contig = np.ascontiguousarray

        def evaluate(
            q0: np.ndarray,
            dq0: np.ndarray,
            ref: np.ndarray,
            u: np.ndarray,
            jac: bool,
            q_ref: np.ndarray | None = None,
        ):
            if q_ref is not None and self._Wq > 0.0:  # the kernel reads the plan from ref[:, 3:7]
                ref = np.concatenate([ref, q_ref], axis=1)
            kp = predictor.kernel_params
            assert kp is not None  # checked when fused() was built; set_params keeps the shape
            waT, wa, wo, bo, A, B, mode, _, wl = kp
            Np = ref.shape[0]
            key = (Np, Nc, wa.shape[0], wo.shape[0])
            ws = cache.get(key)
            if ws is None:
                nu, ng = 4 * Nc, ng_of(Np)
                ws = (
                    ng,
                    empty(nu),
                    empty((nu, nu)),
                    empty((ng, nu)),
                    empty(k.work_size(Np, Nc, M, *key[2:])),
                )
                cache[key] = ws
            ng, grad, hess, G, work = ws
            q, dq, g, DP, DO = empty((Np, 4)), empty((Np, 4)), empty(ng), empty(Np), empty(Np)
            if jac:
                nu = 4 * Nc
                grad, hess, G = empty(nu), empty((nu, nu)), empty((ng, nu))
            f = k.evaluate(
                contig(q0, dtype=np.float64),
                contig(dq0, dtype=np.float64),
                contig(u, dtype=np.float64),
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
                jac,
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
            out = CostEval(f=f, g=g, D_P=DP, D_O=DO)
            if jac:
                out.grad, out.hess, out.jac_g = grad, hess, G
            return out, q, dq

        return evaluate

    def outer_derivatives(
        self, q: np.ndarray, ref: np.ndarray, q_ref: np.ndarray | None = None, h: float = 1e-5
    ) -> tuple[np.ndarray, np.ndarray]:
        """Gradient ``g_q`` (Np, 4) and Hessian ``H_q`` (Np, 4, 4) of the cost in the predicted
        postures ``q`` (Np, 4) (the cost is a sum over the steps: ``H_q`` is block-diagonal),
        the Hessian by central differences (step ``h`` [rad]) of the analytic gradient,
        symmetrised (about 1e-9 relative; the compiled kernel's is analytic,
        :func:`nmpc.controller._kernels.outer_hessian`)."""
        Np = q.shape[0]
        eye = np.eye(4 * Np).reshape(Np, 4, 4 * Np)
        zero = np.zeros((Np, 4, 4 * Np))
        dq = np.zeros((Np, 4))

        def grad(qq: np.ndarray) -> np.ndarray:
            ev = self.evaluate(qq, dq, ref, eye, zero, q_ref=q_ref)
            assert ev.grad is not None
            return ev.grad.reshape(Np, 4)

        Hq = np.empty((Np, 4, 4))
        for b in range(4):
            d = np.zeros((Np, 4))
            d[:, b] = h
            Hq[:, :, b] = (grad(q + d) - grad(q - d)) / (2.0 * h)
        return grad(q), 0.5 * (Hq + Hq.transpose(0, 2, 1))

    def exact_hessian(
        self,
        predictor: fastpred.FastPredictor,
        q0: np.ndarray,
        dq0: np.ndarray,
        V: np.ndarray,
        q: np.ndarray,
        dq_du: np.ndarray,
        ref: np.ndarray,
        hold: np.ndarray,
        q_ref: np.ndarray | None = None,
    ) -> np.ndarray:
        """The exact Hessian of the cost in the decision vector ``u`` (4 Nc,), whose held
        inputs ``V = u[hold]`` (Np, 4) predict ``q`` (Np, 4) with ``dq_du`` (Np, 4, 4 Nc):
        ``Σ_j Q_jᵀ H_qj Q_j`` plus the rollout's curvature mapped to ``u``
        (the numpy twin of :func:`nmpc.controller._kernels.exact_hessian`)."""
        g_q, Hq = self.outer_derivatives(q, ref, q_ref)
        H = np.einsum("jai,jab,jbk->ik", dq_du, Hq, dq_du)
        Mh = hold_matrix(hold, dq_du.shape[2])
        return H + Mh.T @ predictor.rollout_curvature(q0, dq0, V, g_q) @ Mh

    def n_constraints(self, Np: int) -> int:
        """Number of entries of ``g`` for horizon ``Np``."""
        n_q = 8 * Np if self._q_lim is not None else 0
        return 8 * Np + (Np * 3 * len(self.obstacles) if self._hard else 0) + n_q

    def evaluate(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        ref: np.ndarray,
        dq_du: np.ndarray | None = None,
        ddq_du: np.ndarray | None = None,
        q_ref: np.ndarray | None = None,
    ) -> CostEval:
        """Cost and constraints at predicted ``q``, ``dq`` (Np, 4), references ``ref`` (Np, 3) [m];
        with ``dq_du``/``ddq_du`` (Np, 4, nu) also their derivatives w.r.t. ``u``. ``q_ref``
        (Np, 4) [rad]: the planned postures at the same steps; with ``posture_weight`` W > 0
        the cost gains ``W Σ_j |q_j - q_ref_j|²`` (planned redundancy)."""
        obs = self.obstacles
        M = len(obs)
        Np = q.shape[0]
        # forward kinematics in the arm's vertical plane: radial R and height Z of the
        # shoulder, elbow, wrist and tip (Np, 4), then rotated by q1
        c1, s1 = np.cos(q[:, 0]), np.sin(q[:, 0])
        phi = np.cumsum(q[:, 1:], axis=1)
        R = np.zeros((Np, 4))
        Z = np.zeros((Np, 4))
        np.cumsum(self._L * np.cos(phi), axis=1, out=R[:, 1:])
        np.cumsum(self._L * np.sin(phi), axis=1, out=Z[:, 1:])
        pts = np.empty((Np, 4, 3))
        pts[:, :, 0] = c1[:, None] * R
        pts[:, :, 1] = s1[:, None] * R
        pts[:, :, 2] = Z
        e = pts[:, 3] - ref  # (Np, 3)
        n2 = (e * e).sum(axis=1)
        DP = np.sqrt(n2 + self._delta2)
        expP = np.exp(DP)
        f = float(self._cP * (expP - self._eP0).sum())
        if M:
            a = pts[:, :3]  # segment starts (Np, 3, 3)
            ab = pts[:, 1:] - a
            ac = self._centers - a[:, :, None, :]  # (Np, 3, M, 3)
            t = (ac @ ab[..., None])[..., 0]  # (Np, 3, M); |ab| is the link length
            t *= self._inv_L2[:, None]
            np.maximum(t, 0.0, out=t)
            np.minimum(t, 1.0, out=t)
            v = ac - t[..., None] * ab[:, :, None, :]  # closest point -> centre
            dist = np.sqrt((v * v).sum(axis=3))
            d = dist - self._rr  # (Np, 3, M)
            dflat = d.reshape(Np, -1)  # (Np, 3M)
            dmin = dflat.min(axis=1)
            z = np.exp(-self._kappa * (dflat - dmin[:, None]))
            zs = z.sum(axis=1)
            DO = dmin - np.log(zs) / self._kappa
            expO = np.exp(-DO)
            f += float(self._cR * (expO - self._eO0).sum())
        else:
            dmin = np.full(Np, np.inf)
            f -= float(self._cR * self._eO0 * Np)
        posture = q_ref is not None and self._Wq > 0.0
        if posture:
            dqr = q - q_ref
            f += self._Wq * float((dqr * dqr).sum())
        ng = self.n_constraints(Np)
        g = np.empty(ng)
        nv = 4 * Np
        np.subtract(self._dq_max, dq.reshape(-1), out=g[:nv])
        np.add(self._dq_max, dq.reshape(-1), out=g[nv : 2 * nv])
        n_c = Np * 3 * M if self._hard else 0
        if self._hard:
            np.subtract(d.reshape(-1), self._dmin, out=g[2 * nv : 2 * nv + n_c])
        if self._q_lim is not None:
            o = 2 * nv + n_c
            g[o : o + nv] = (self._q_lim[1] - q).reshape(-1)
            g[o + nv : o + 2 * nv] = (q - self._q_lim[0]).reshape(-1)
        out = CostEval(f=f, g=g, D_P=np.sqrt(n2), D_O=dmin)
        if dq_du is None or ddq_du is None:
            return out
        nu = dq_du.shape[-1]
        # d(R, Z)/du of points 1..3 through the planar Jacobian: d R_k / d q_i = -(Z_k - Z_{i-1}),
        # d Z_k / d q_i = R_k - R_{i-1} for joints i = 2..k+1 (cumulative sums over the joints)
        Qu = dq_du[:, 1:]  # (Np, 3, nu)
        CQ = np.cumsum(Qu, axis=1)
        CZQ = np.cumsum(Z[:, :3, None] * Qu, axis=1)
        CRQ = np.cumsum(R[:, :3, None] * Qu, axis=1)
        dR = CZQ - Z[:, 1:, None] * CQ
        dZ = R[:, 1:, None] * CQ - CRQ
        Rq1 = R[:, 1:, None] * dq_du[:, None, 0]  # (Np, 3, nu): d/dq1 part times dq1/du
        Pu = np.zeros((Np, 4, 3, nu))  # d point / d u
        c1e, s1e = c1[:, None, None], s1[:, None, None]
        Pu[:, 1:, 0] = c1e * dR - s1e * Rq1
        Pu[:, 1:, 1] = s1e * dR + c1e * Rq1
        Pu[:, 1:, 2] = dZ
        dee_du = Pu[:, 3]  # (Np, 3, nu)
        # tracking: d f / d ee and its curvature in ee
        n_hat = e / DP[:, None]
        w1 = self._cP * expP  # phi' = phi''
        nd = (n_hat[:, None, :] @ dee_du)[:, 0]  # (Np, nu)
        grad = w1 @ nd
        # Curvature in ee: phi'(D)/D I + phi''(D) n n^T. It majorises the exact Hessian
        # phi'' n n^T + phi'/D (I - n n^T) (the norm is a cone: its exact radial
        # curvature ~ delta²/D³ makes Newton overshoot; the isotropic phi'/D term is the
        # reweighted least-squares model, which steps straight to e = 0) and is PSD.
        Aw = (dee_du * np.sqrt(w1 / DP)[:, None, None]).reshape(-1, nu)
        Bw = nd * np.sqrt(w1)[:, None]
        hess = Aw.T @ Aw + Bw.T @ Bw
        if M:
            # d d_{j,s,m} / d u = -n · d(closest point)/du, closest point = a + t (b - a) (t fixed:
            # it is optimal or clamped)
            nrm = v / np.maximum(dist, 1e-12)[..., None]  # (Np, 3, M, 3)
            Pa = Pu[:, :3]  # (Np, 3, 3, nu)
            dd_du = -(nrm @ Pa + (t[..., None] * nrm) @ (Pu[:, 1:] - Pa))  # (Np, 3, M, nu)
            dd_du = dd_du.reshape(Np, -1, nu)  # (Np, 3M, nu)
            wsm = z / zs[:, None]
            dDO = (wsm[:, None, :] @ dd_du)[:, 0]  # (Np, nu)
            w2 = self._cR * expO
            grad -= w2 @ dDO
            Cw = dDO * np.sqrt(w2)[:, None]
            hess += Cw.T @ Cw
        if posture:  # exact gradient; Gauss-Newton curvature (exact: the term is quadratic in q)
            Qf = dq_du.reshape(-1, nu)
            grad += 2.0 * self._Wq * (dqr.reshape(-1) @ Qf)
            hess += 2.0 * self._Wq * (Qf.T @ Qf)
        G = np.empty((ng, nu))
        Dq = ddq_du.reshape(-1, nu)
        np.negative(Dq, out=G[:nv])
        G[nv : 2 * nv] = Dq
        if self._hard:
            G[2 * nv : 2 * nv + n_c] = dd_du.reshape(-1, nu)
        if self._q_lim is not None:
            o = 2 * nv + n_c
            Qall = dq_du.reshape(-1, nu)
            np.negative(Qall, out=G[o : o + nv])
            G[o + nv : o + 2 * nv] = Qall
        out.grad, out.hess, out.jac_g = grad, hess, G
        return out
