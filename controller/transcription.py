"""The NMPC's prediction model, kinematics and cost eq. 10 as CasADi expressions.

The same arithmetic as :class:`~nmpc.controller.fastpred.FastPredictor` (one step of the
four nets), :mod:`nmpc.controller.geometry` (link points, capsule-sphere distances) and
:class:`~nmpc.controller.cost.NmpcCost` (the stage cost of eq. 10 with the smooth norm and
the soft minimum), written symbolically with the trained weights as constants. Every
function takes the ``casadi`` module as its first argument, so importing this module needs
no CasADi: the ``dompc`` controller (:mod:`nmpc.controller.dompc`) and the solver
benchmarks (``benchmarks/nmpc_solver.py``, ``benchmarks/nmpc_acados.py``) import it with
their own CasADi.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from nmpc import NmpcError
from nmpc.controller.fastpred import NetParams
from nmpc.controller.geometry import Arm, Spheres

__all__ = ["CostTerms", "ca_distances", "ca_points", "ca_step"]


def ca_step(ca: Any, p: NetParams, V: Any, q: Any, dq: Any) -> tuple[Any, Any]:
    """One step of the four nets in CasADi symbols: ``(q+, dq+)`` for the input ``V`` (4,)
    at ``(q, dq)`` (the same arithmetic as :class:`~nmpc.controller.fastpred.FastPredictor`).
    A context model's context is already in its first-layer biases (``NetParams.context``)."""
    if p.layout not in ("paper", "all_voltages"):
        raise NmpcError(f"input layout {p.layout!r} is not transcribed")
    qn, dqn = [], []
    for i in range(4):
        vin = V[i] if p.layout == "paper" else V
        x = (ca.vertcat(vin, q, dq) - ca.DM(p.x_mean[i])) / ca.DM(p.x_std[i])
        a = x
        for li, (w, b) in enumerate(zip(p.weights, p.biases, strict=True)):
            a = ca.mtimes(ca.DM(w[i]), a) + ca.DM(b[i])
            if li < len(p.weights) - 1:
                a = ca.tanh(a)
        if p.linear is not None:
            a = a + ca.mtimes(ca.DM(p.linear[i]), x)
        y = a * ca.DM(p.y_std[i]) + ca.DM(p.y_mean[i])
        qn.append(q[i] + y[0] if p.increment else y[0])
        if p.predict_velocity:
            dqn.append(dq[i] + y[1] if p.increment else y[1])
    qn = ca.vertcat(*qn)
    dqn = ca.vertcat(*dqn) if p.predict_velocity else (qn - q) / p.Ts
    return qn, dqn


def ca_points(ca: Any, q: Any, arm: Arm) -> list:
    """Shoulder, elbow, wrist and tip (3,) of the posture ``q`` (forward kinematics)."""
    L = arm.lengths
    phi = [q[1], q[1] + q[2], q[1] + q[2] + q[3]]
    rho, z = 0, 0
    pts = [ca.DM.zeros(3)]
    for k in range(3):
        rho = rho + L[k] * ca.cos(phi[k])
        z = z + L[k] * ca.sin(phi[k])
        pts.append(ca.vertcat(ca.cos(q[0]) * rho, ca.sin(q[0]) * rho, z))
    return pts


def ca_distances(ca: Any, pts: list, arm: Arm, obs: Spheres) -> list:
    """Capsule-sphere surface distances [m], links x obstacles (the order of ``g``)."""
    ds = []
    for s in range(3):
        a_, ab = pts[s], pts[s + 1] - pts[s]
        for m in range(len(obs)):
            c = ca.DM(obs.centers[m])
            t = ca.fmin(ca.fmax(ca.dot(c - a_, ab) / ca.dot(ab, ab), 0.0), 1.0)
            ds.append(ca.norm_2(c - (a_ + t * ab)) - obs.radii[m] - arm.link_radius)
    return ds


@dataclass
class CostTerms:
    """Constants of eq. 10 for one controller configuration."""

    cP: float
    eP0: float
    cR: float
    eO0: float
    delta: float
    kappa: float

    @classmethod
    def of(cls, cfg) -> CostTerms:
        return cls(
            cfg.Q / (math.exp(cfg.DP_max) - math.exp(cfg.DP_min)),
            math.exp(cfg.DP_min),
            cfg.R / (math.exp(-cfg.DO_min) - math.exp(-cfg.DO_max)),
            math.exp(-cfg.DO_max),
            float(cfg.smooth_delta),
            float(getattr(cfg, "softmin_sharpness", 200.0)),
        )

    def softmin(self, ca, ds: list):
        return -ca.log(sum(ca.exp(-self.kappa * d) for d in ds)) / self.kappa

    def psi(self, ca, e, DO):
        """The stage cost as a function of the tracking error ``e`` (3,) and the soft minimum
        ``DO`` (None without obstacles): a convex function of ``(e, DO)``."""
        f = self.cP * (ca.exp(ca.sqrt(ca.sumsqr(e) + self.delta**2)) - self.eP0)
        if DO is None:
            return f - self.cR * self.eO0
        return f + self.cR * (ca.exp(-DO) - self.eO0)
