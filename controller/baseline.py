"""Classical redundancy-resolution baseline (``--controller jacobian``).

The peer that users would reach for instead of an NMPC (the paper's refs. [2]-[4]):
resolved-rate control with the Jacobian pseudo-inverse and obstacle avoidance by
gradient projection into the null space, followed by a joint-level servo that
turns joint velocities into motor voltages.

Unlike the neuro-NMPC, **this baseline knows the plant**: the link lengths
``l2, l3, l4`` (forward kinematics and Jacobian) and the motor and gear constants
``Ra, KT, KE, Bm, r`` and the joint viscous friction ``Dv`` (the velocity
feed-forward), all read from ``wf.plant``. It does not know the masses or the
payload; the integral part of the joint servo absorbs gravity and load.

One step at ``t = k Ts`` (the loop calls :meth:`JacobianController.step` once per
``Ts`` and holds the voltages for ``Ts``):

1. **Aim.** The end-effector should be at ``aim = ee + [p(t+Ts) - p(t)] + g (p(t) - ee)``
   after one period: feed-forward of the moving reference ``p`` plus a proportional
   correction of the position error, ``g = position_gain`` being the fraction of the
   error removed per step (``g = 1``: aim at the reference at ``t + Ts``); the correction is
   capped at ``max_correction_m`` so that a large error (a dropped payload) is recovered
   without violent motion.
2. **Pseudo-inverse.** The joint increment ``dq_task`` with ``ee(q + dq_task) = aim`` by
   a few Newton steps ``dq += J^+ (aim - ee(q + dq))``; ``J^+`` is the damped
   least-squares inverse ``J^T (J J^T + lam^2 I)^-1``, with ``lam`` growing only
   when the manipulability ``w = sqrt(det J J^T)`` drops below ``w_threshold``.
3. **Null space.** The clearance potential
   ``P(q) = 1/2 sum_pairs max(0, d_act - d_p(q))^2`` over every link-capsule /
   obstacle-sphere pair (surface distances ``d_p`` [m] from
   :func:`nmpc.controller.geometry.clearances_jac`) is descended inside the null
   space: ``dq_null = -k_null Ts (I - J^+ J) grad P``, capped at ``null_speed_max`` —
   to first order it does not move the end-effector, it only uses the redundant DOF.
4. **Velocity limit.** ``dq_cmd = (dq_task + dq_null) / Ts`` is scaled as a whole
   so that no joint exceeds ``dq_max`` (eq. 13, 400 deg/s), keeping its direction.
5. **Voltages.** ``V = Kv dq_cmd + V_g + kp Kv e + I`` with the steady-state motor gain
   ``Kv = (KE + Ra (Bm + r^2 Dv) / KT) / r`` [V s/rad] (``~ KE / r``), the joint-level
   velocity error ``e = dq_cmd(k-1) - dq(k)`` of the last period (``dq(k)`` measured at its
   end, or the mean ``(q(k) - q(k-1)) / Ts``) and the integral ``I`` [V] of the load the
   plant showed, ``y = V(k-1) - Kv dq(k)``, beyond the gravity model ``V_g``:
   ``I += ki (y - V_g(q(k)) - I)`` (frozen while saturated; ``ki = 1`` without gravity
   model is ``I += Kv e``). Clipped to ``+-V_max``.
6. **Adaptive gravity compensation** (``adapt_gravity``, on by default). At the slow
   sampling of the paper (Ts = 0.5 s) a joint integrator alone lags the
   posture-dependent gravity load of a 20 kg payload by metres. With the link
   lengths known, the load voltage is linear in the unknown masses,
   ``V_g(q) = (r Ra / KT) g Y(q) theta``, ``Y[:, b] = d z_b / d q`` for the centres of
   links 2-4 (uniform rods, SPEC section 1) and the tip (payload), ``theta = (m2, m3,
   m4, m_tip)`` [kg]. After each period the measured steady state gives
   ``V(k-1) - Kv dq(k) ~ V_g(q(k))``; ``theta`` follows by recursive least squares with
   forgetting, and ``V_g`` at the mid-period posture ``q + dq_cmd Ts / 2`` is added to ``V``.
   The masses are estimated, never read from the workflow.

All angles in rad, lengths in m, times in s, voltages in V.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nmpc import NmpcError
from nmpc.controller.geometry import (
    Arm,
    Spheres,
    clearances,
    clearances_jac,
    end_effector,
    end_effector_jac,
    link_points_jac,
)
from nmpc.controller.kinds import ControlStep
from nmpc.controller.path import Reference

if TYPE_CHECKING:
    from nmpc.workflows.schema import Workflow

__all__ = [
    "BaselineGains",
    "BaselineResult",
    "JacobianController",
    "MotorServo",
    "clearance_potential",
    "damped_pinv",
]


@dataclass(frozen=True)
class BaselineGains:
    """Tuning of :class:`JacobianController` (units in the field comments)."""

    position_gain: float = 1.0  # fraction of the end-effector error removed per step [-], (0, 1]
    max_correction_m: float = 0.1  # cap on the position correction per step [m]
    newton_iters: int = 3  # Newton steps to land on the aim point [-]
    w_threshold: float = 0.02  # manipulability below which damping starts [m^3/rad^3]
    lam_max: float = 0.05  # damping at zero manipulability [m]
    d_act: float = 0.15  # clearance below which the potential acts [m]
    k_null: float = 20.0  # null-space gradient gain [rad^2/(m^2 s)]
    null_speed_max: float = 1.0  # cap on the null-space joint speed [rad/s]
    kp: float = 0.0  # joint-level proportional gain on the velocity error [-]
    ki: float = 1.0  # joint-level integral gain per step on the velocity error [-]
    end_velocity: bool = (
        True  # velocity error from the measured dq at the end of the period (else the mean)
    )
    adapt_gravity: bool = True  # adaptive gravity compensation (masses by recursive least squares)
    forgetting: float = 0.98  # RLS forgetting factor per step [-], (0, 1]
    mass_prior_kg: float = 10.0  # prior std of the estimated masses [kg]

    def __post_init__(self) -> None:
        if not 0.0 < self.position_gain <= 1.0:
            raise NmpcError("baseline position_gain must be in (0, 1]")
        if not 0.0 < self.forgetting <= 1.0:
            raise NmpcError("baseline forgetting must be in (0, 1]")
        if self.newton_iters < 1:
            raise NmpcError("baseline newton_iters must be >= 1")
        for name in (
            "max_correction_m",
            "w_threshold",
            "lam_max",
            "d_act",
            "k_null",
            "null_speed_max",
            "kp",
            "ki",
            "mass_prior_kg",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0.0):
                raise NmpcError(f"baseline {name} must be finite and >= 0")


@dataclass(kw_only=True)
class BaselineResult(ControlStep):
    """One control step: the fields the closed loop reads, plus the baseline's internals.

    ``cost`` is the tracking term of eq. 10 at the aim point, 1 - 0 normalised
    (for the log; the baseline minimises nothing). ``status`` is always ``"ok"``:
    the baseline cannot fail, it saturates.
    """

    dq_cmd: np.ndarray = field(default_factory=lambda: np.zeros(4))  # (4,) [rad/s]
    dq_null: np.ndarray = field(default_factory=lambda: np.zeros(4))  # (4,) [rad] over Ts
    aim: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) [m]


def damped_pinv(J: np.ndarray, w_threshold: float = 0.02, lam_max: float = 0.05) -> np.ndarray:
    """Damped least-squares inverse ``J^T (J J^T + lam^2 I)^-1`` of a (3, 4) Jacobian [rad/m].

    ``lam^2 = lam_max^2 (1 - (w / w_threshold)^2)`` when the manipulability
    ``w = sqrt(det(J J^T))`` [m^3/rad^3] is below ``w_threshold``, else 0 (the exact
    Moore-Penrose pseudo-inverse of a full-rank ``J``).
    """
    JJt = J @ J.T
    w = float(np.sqrt(max(np.linalg.det(JJt), 0.0)))
    lam2 = lam_max**2 * (1.0 - (w / w_threshold) ** 2) if w < w_threshold else 0.0
    return J.T @ np.linalg.inv(JJt + lam2 * np.eye(J.shape[0]))


def clearance_potential(
    q: np.ndarray, obstacles: Spheres, arm: Arm, d_act: float
) -> tuple[float, np.ndarray]:
    """``P(q) = 1/2 sum max(0, d_act - d_p)^2`` [m^2] and its gradient (4,) [m^2/rad].

    ``d_p`` are the capsule-sphere surface distances of links 2-4 to every obstacle.
    """
    if len(obstacles) == 0:
        return 0.0, np.zeros(4)
    d, dd = clearances_jac(np.asarray(q, dtype=float), obstacles, arm)  # (3, M), (3, M, 4)
    pen = np.maximum(0.0, d_act - d)
    return 0.5 * float(np.sum(pen**2)), -np.einsum("sm,smq->q", pen, dd)


class MotorServo:
    """Joint velocities -> motor voltages (steps 5-6 of the module doc), shared by the
    Jacobian baseline and :class:`~nmpc.controller.qpik.QpIkController`.

    Knows the motor and gear constants ``Ra, KT, KE, Bm, r``, the joint viscous friction
    ``Dv``, ``g`` and the link lengths (gravity regressor); estimates the masses online.
    Uses the servo fields of :class:`BaselineGains` (``kp``, ``ki``, ``end_velocity``,
    ``adapt_gravity``, ``forgetting``, ``mass_prior_kg``).
    """

    def __init__(self, wf: Workflow, gains: BaselineGains | None = None) -> None:
        self.gains = gains or BaselineGains()
        p = wf.plant
        self.Ts = float(wf.Ts)
        self.arm = Arm.from_config(p, wf.controller.link_radius)
        self._Vg_per_Nm = p.r * p.Ra / p.KT  # joint torque -> voltage [V/(N m)]
        self._g = p.g
        self.Kv = (p.KE + p.Ra * (p.Bm + p.r**2 * p.Dv) / p.KT) / p.r
        self.V_max = float(min(p.V_max, wf.controller.V_max))
        self.reset()

    def reset(self) -> None:
        """Forget the integral state, the mass estimate and the last command."""
        self._I = np.zeros(4)
        self.theta = np.zeros(4)
        self._P = np.eye(4) * self.gains.mass_prior_kg**2
        self._V_prev: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None
        self._dq_cmd_prev = np.zeros(4)

    def gravity_regressor(self, q: np.ndarray) -> np.ndarray:
        """``Y`` (4, 4) [V/kg]: load voltage of each joint per kg at the centres of links 2-4 and the tip."""
        _, J = link_points_jac(np.asarray(q, dtype=float), self.arm)
        dz = J[:, 2, :]  # (4 points, 4 joints): d z / d q of shoulder, elbow, wrist, tip
        bodies = np.stack(
            [0.5 * (dz[0] + dz[1]), 0.5 * (dz[1] + dz[2]), 0.5 * (dz[2] + dz[3]), dz[3]], axis=1
        )
        return self._Vg_per_Nm * self._g * bodies

    def load_voltage(self, q: np.ndarray) -> np.ndarray:
        """Estimated load voltage (4,) [V] at ``q``: gravity model plus the integral."""
        return self.gravity_regressor(q) @ self.theta + self._I

    def _update_masses(self, q: np.ndarray, y_load: np.ndarray) -> None:
        """One RLS step on ``y_load = Y(q) theta`` [V] (joint 1 carries no gravity)."""
        Y = self.gravity_regressor(q)[1:]
        y = y_load[1:]
        lam = self.gains.forgetting
        S = Y @ self._P @ Y.T + lam * np.eye(3) * self._Vg_per_Nm**2
        try:
            K = self._P @ Y.T @ np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return  # a degenerate step (the covariance wound up): the estimate stays
        theta = self.theta + K @ (y - Y @ self.theta)
        P = (self._P - K @ Y @ self._P) / lam
        if not (np.isfinite(theta).all() and np.isfinite(P).all()):
            return
        self.theta = theta
        self._P = 0.5 * (P + P.T)

    def voltages(self, q: np.ndarray, dq: np.ndarray, dq_cmd: np.ndarray) -> np.ndarray:
        """Voltages (4,) [V] that drive the joints at ``dq_cmd`` [rad/s] over the next period,
        from the measurement ``q`` [rad], ``dq`` [rad/s] (velocity feed-forward, joint-level
        correction of the last period's velocity error, integral and adaptive gravity load)."""
        g = self.gains
        dq_m = np.asarray(dq, dtype=float).reshape(4)
        e = np.zeros(4)
        I_new = self._I
        if self._V_prev is not None and self._q_prev is not None:
            v = dq_m if g.end_velocity else (q - self._q_prev) / self.Ts
            e = self._dq_cmd_prev - v
            y_load = self._V_prev - self.Kv * v  # load voltage the plant showed [V]
            model = np.zeros(4)
            if g.adapt_gravity:
                self._update_masses(q, y_load - self._I)
                model = self.gravity_regressor(q) @ self.theta
            I_new = self._I + g.ki * (y_load - model - self._I)
        V_g = (
            self.gravity_regressor(q + 0.5 * dq_cmd * self.Ts) @ self.theta
            if g.adapt_gravity
            else np.zeros(4)
        )
        V_raw = self.Kv * dq_cmd + V_g + g.kp * self.Kv * e + I_new
        V = np.clip(V_raw, -self.V_max, self.V_max)
        # Anti-windup: the integral moves only on joints that are not driven into saturation.
        self._I = np.where(np.abs(V_raw) < self.V_max, I_new, self._I)
        self._q_prev = np.array(q, dtype=float)
        self._V_prev = V.copy()
        self._dq_cmd_prev = np.array(dq_cmd, dtype=float)
        return V


class JacobianController:
    """Resolved-rate pseudo-inverse control with null-space obstacle avoidance (see module doc).

    Parameters
    ----------
    wf : Workflow
        Uses ``Ts``, ``plant`` (link lengths, motor constants, ``V_max``),
        ``controller`` (``link_radius``, ``V_max``, ``dq_max_deg_s``, eq. 10 ranges)
        and ``obstacles``.
    path : Reference
        Anything with ``reference(t)`` -> (3,) [m].
    gains : BaselineGains, optional
    """

    def __init__(self, wf: Workflow, path: Reference, gains: BaselineGains | None = None) -> None:
        self.Ts = float(wf.Ts)
        self.gains = gains or BaselineGains()
        p = wf.plant
        self.arm = Arm.from_config(p, wf.controller.link_radius)
        self.obstacles = Spheres.from_config(wf.obstacles)
        self.servo = MotorServo(wf, self.gains)
        self.dq_max = float(np.deg2rad(wf.controller.dq_max_deg_s))
        lo, hi = wf.joint_limits_deg()
        self.q_lo, self.q_hi = np.radians(np.asarray(lo)), np.radians(np.asarray(hi))
        c = wf.controller
        self._Q, self._dp_min, self._dp_max = c.Q, c.DP_min, c.DP_max
        if not isinstance(path, Reference):
            raise NmpcError("baseline: the path must provide reference(t)")
        self._ref = path.reference
        self.reset()

    def reset(self, *_: Any) -> None:
        """Forget the integral state, the mass estimate and the last command."""
        self.servo.reset()

    @property
    def Kv(self) -> float:
        """Steady-state motor gain [V s/rad] (see :class:`MotorServo`)."""
        return self.servo.Kv

    @property
    def theta(self) -> np.ndarray:
        """Estimated masses (m2, m3, m4, m_tip) [kg]."""
        return self.servo.theta

    def gravity_regressor(self, q: np.ndarray) -> np.ndarray:
        """See :meth:`MotorServo.gravity_regressor`."""
        return self.servo.gravity_regressor(q)

    def load_voltage(self, q: np.ndarray) -> np.ndarray:
        """See :meth:`MotorServo.load_voltage`."""
        return self.servo.load_voltage(q)

    # -- kinematic layers --------------------------------------------------------
    def aim_point(self, t: float, ee: np.ndarray) -> np.ndarray:
        """End-effector target one period ahead (step 1 of the module doc) [m]."""
        p_now = np.asarray(self._ref(t), dtype=float)
        p_next = np.asarray(self._ref(t + self.Ts), dtype=float)
        corr = self.gains.position_gain * (p_now - ee)
        n = float(np.linalg.norm(corr))
        if n > self.gains.max_correction_m:
            corr *= self.gains.max_correction_m / n
        return ee + (p_next - p_now) + corr

    def task_increment(self, q: np.ndarray, aim: np.ndarray) -> np.ndarray:
        """Joint increment (4,) [rad] that puts the end-effector on ``aim`` (step 2)."""
        g = self.gains
        dq = np.zeros(4)
        for _ in range(g.newton_iters):
            ee, J = end_effector_jac(q + dq, self.arm)
            dq = dq + damped_pinv(J, g.w_threshold, g.lam_max) @ (aim - ee)
        return dq

    def null_increment(self, q: np.ndarray) -> np.ndarray:
        """Null-space joint increment (4,) [rad] over one period descending the clearance potential."""
        g = self.gains
        _, grad = clearance_potential(q, self.obstacles, self.arm, g.d_act)
        if not np.any(grad):
            return np.zeros(4)
        _, J = end_effector_jac(q, self.arm)
        Jp = damped_pinv(J, g.w_threshold, g.lam_max)
        N = np.eye(4) - Jp @ J
        dq = -g.k_null * self.Ts * (N @ grad)
        cap = g.null_speed_max * self.Ts
        n = float(np.linalg.norm(dq))
        return dq * (cap / n) if n > cap else dq

    def limit_joints(self, q: np.ndarray, dq_cmd: np.ndarray) -> np.ndarray:
        """Clip ``dq_cmd`` (4,) [rad/s] so that ``q + dq_cmd Ts`` stays within the joint limits
        (a joint outside them is commanded back towards them)."""
        target = np.clip(q + dq_cmd * self.Ts, self.q_lo, self.q_hi)
        return (target - q) / self.Ts

    def limit_velocity(self, dq_cmd: np.ndarray) -> np.ndarray:
        """Scale ``dq_cmd`` (4,) [rad/s] so that ``max |dq_i| <= dq_max``, direction kept."""
        m = float(np.max(np.abs(dq_cmd)))
        return dq_cmd * (self.dq_max / m) if m > self.dq_max else dq_cmd

    # -- the loop interface -----------------------------------------------------
    def step(self, t: float, q: np.ndarray, dq: np.ndarray) -> BaselineResult:
        """Voltages (4,) [V] for the measurement ``q`` [rad], ``dq`` [rad/s] at time ``t`` [s]."""
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float).reshape(4)
        if not np.all(np.isfinite(q)):
            raise NmpcError("baseline: non-finite joint measurement")
        g = self.gains
        ee = end_effector(q, self.arm)
        aim = self.aim_point(t, ee)
        d_task = self.task_increment(q, aim)
        d_null = self.null_increment(q)
        dq_cmd = self.limit_velocity(self.limit_joints(q, (d_task + d_null) / self.Ts))

        V = self.servo.voltages(q, dq, dq_cmd)

        dp = float(
            np.linalg.norm(
                end_effector(q + dq_cmd * self.Ts, self.arm) - np.asarray(self._ref(t + self.Ts))
            )
        )
        cost = (
            self._Q
            * (np.exp(dp) - np.exp(self._dp_min))
            / (np.exp(self._dp_max) - np.exp(self._dp_min))
        )
        return BaselineResult(
            V=V,
            cost=float(cost),
            status="ok",
            iterations=g.newton_iters,
            solve_time_s=time.perf_counter() - t0,
            predicted_q=None,
            dq_cmd=dq_cmd,
            dq_null=d_null,
            aim=aim,
        )

    def min_clearance(self, q: np.ndarray) -> float:
        """Smallest capsule-sphere surface distance at ``q`` [m] (+inf without obstacles)."""
        if len(self.obstacles) == 0:
            return float("inf")
        return float(clearances(np.asarray(q, dtype=float), self.obstacles, self.arm).min())
