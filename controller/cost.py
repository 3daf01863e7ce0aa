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
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nmpc import NmpcError
from nmpc.controller.geometry import Arm, Spheres, link_points, link_points_jac, segment_sphere_distance

__all__ = ["CostEval", "NmpcCost"]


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


class NmpcCost:
    """Cost eq. 10 and constraints of the NMPC for fixed weights, arm and obstacles.

    ``cfg`` is a :class:`~nmpc.workflows.schema.ControllerConfig` (Q, R, ranges,
    ``smooth_delta``, ``softmin_sharpness``, ``hard_clearance``, ``min_clearance``,
    ``dq_max_deg_s``).
    """

    def __init__(self, cfg: object, arm: Arm, obstacles: Spheres):
        self.cfg = cfg
        self.arm = arm
        self.obstacles = obstacles
        c = cfg
        self._cP = c.Q / (math.exp(c.DP_max) - math.exp(c.DP_min))  # type: ignore[attr-defined]
        self._eP0 = math.exp(c.DP_min)  # type: ignore[attr-defined]
        self._cR = c.R / (math.exp(-c.DO_min) - math.exp(-c.DO_max))  # type: ignore[attr-defined]
        self._eO0 = math.exp(-c.DO_max)  # type: ignore[attr-defined]
        self._delta2 = float(c.smooth_delta) ** 2  # type: ignore[attr-defined]
        self._kappa = float(getattr(c, "softmin_sharpness", 200.0))
        self._dq_max = math.radians(c.dq_max_deg_s)  # type: ignore[attr-defined]
        self._hard = bool(c.hard_clearance) and len(obstacles) > 0  # type: ignore[attr-defined]
        self._dmin = float(c.min_clearance)  # type: ignore[attr-defined]
        if not (self._kappa > 0):
            raise NmpcError("softmin_sharpness must be positive")

    def n_constraints(self, Np: int) -> int:
        """Number of entries of ``g`` for horizon ``Np``."""
        return 8 * Np + (Np * 3 * len(self.obstacles) if self._hard else 0)

    def evaluate(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        ref: np.ndarray,
        dq_du: np.ndarray | None = None,
        ddq_du: np.ndarray | None = None,
    ) -> CostEval:
        """Cost and constraints at predicted ``q``, ``dq`` (Np, 4), references ``ref`` (Np, 3) [m];
        with ``dq_du``/``ddq_du`` (Np, 4, nu) also their derivatives w.r.t. ``u``."""
        jac = dq_du is not None
        arm, obs = self.arm, self.obstacles
        M = len(obs)
        if jac:
            pts, Jp = link_points_jac(q, arm)
        else:
            pts = link_points(q, arm)
        e = pts[:, 3, :] - ref  # (Np, 3)
        n2 = np.einsum("jk,jk->j", e, e)
        DP = np.sqrt(n2 + self._delta2)
        expP = np.exp(DP)
        f = float(self._cP * (expP - self._eP0).sum())
        if M:
            d, ga, gb = segment_sphere_distance(pts[:, :3], pts[:, 1:], obs.centers, obs.radii, arm.link_radius)
            dflat = d.reshape(d.shape[0], -1)  # (Np, 3M)
            dmin = dflat.min(axis=1)
            z = np.exp(-self._kappa * (dflat - dmin[:, None]))
            zs = z.sum(axis=1)
            DO = dmin - np.log(zs) / self._kappa
            expO = np.exp(-DO)
            f += float(self._cR * (expO - self._eO0).sum())
        else:
            dmin = np.full(q.shape[0], np.inf)
            f -= float(self._cR * self._eO0 * q.shape[0])
        vel = np.concatenate([(self._dq_max - dq).ravel(), (self._dq_max + dq).ravel()])
        g = np.concatenate([vel, (d.ravel() - self._dmin)]) if self._hard else vel
        out = CostEval(f=f, g=g, D_P=np.sqrt(n2), D_O=dmin)
        if not jac:
            return out
        nu = dq_du.shape[-1]
        # tracking: d f / d ee and its exact Hessian in ee
        Jee = Jp[:, 3]  # (Np, 3, 4)
        dee_du = np.einsum("jkq,jqu->jku", Jee, dq_du)  # (Np, 3, nu)
        n_hat = e / DP[:, None]
        w1 = self._cP * expP  # phi' = phi''
        grad = np.einsum("j,jk,jku->u", w1, n_hat, dee_du)
        # Curvature in ee: phi'(D)/D I + phi''(D) n n^T. It majorises the exact Hessian
        # phi'' n n^T + phi'/D (I - n n^T) (the norm is a cone: its exact radial
        # curvature ~ delta²/D³ makes Newton overshoot; the isotropic phi'/D term is the
        # reweighted least-squares model, which steps straight to e = 0) and is PSD.
        nd = np.einsum("jk,jku->ju", n_hat, dee_du)
        hess = np.einsum("j,jku,jkv->uv", w1 / DP, dee_du, dee_du) + np.einsum("j,ju,jv->uv", w1, nd, nd)
        if M:
            # d d_{j,s,m} / d q: chain through both segment ends
            dd_dq = np.einsum("jsmk,jskq->jsmq", ga, Jp[:, :3]) + np.einsum("jsmk,jskq->jsmq", gb, Jp[:, 1:])
            dd_du = np.einsum("jsmq,jqu->jsmu", dd_dq, dq_du).reshape(q.shape[0], -1, nu)  # (Np, 3M, nu)
            wsm = z / zs[:, None]
            dDO = np.einsum("jp,jpu->ju", wsm, dd_du)  # (Np, nu)
            w2 = self._cR * expO
            grad -= np.einsum("j,ju->u", w2, dDO)
            hess += np.einsum("j,ju,jv->uv", w2, dDO, dDO)
        G = np.concatenate([-ddq_du.reshape(-1, nu), ddq_du.reshape(-1, nu)])
        if self._hard:
            G = np.concatenate([G, dd_du.reshape(-1, nu)])
        out.grad, out.hess, out.jac_g = grad, hess, G
        return out
