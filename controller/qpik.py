"""QP-based differential inverse kinematics (``--controller qpik``).

The controller a robotics engineer would build today with a QP library: every control
period a small quadratic programme in the joint velocities ``dq`` (4,) [rad/s] puts the
end-effector on the moving reference, uses the redundant degree of freedom for a posture
task, and keeps the links off the obstacles with **hard** constraints (where the Jacobian
baseline only descends a clearance gradient in the null space). The joint velocities then
go through the same motor servo as the Jacobian baseline
(:class:`~nmpc.controller.baseline.MotorServo`).

Like the Jacobian baseline, **it knows the plant**: the link lengths (forward kinematics,
Jacobians, capsule distances) and the motor and gear constants (velocity feed-forward);
it estimates the masses online and never reads them.

The QP of one (sub-)step of length ``dt`` at the posture ``q`` (settings: ``[qpik]``)::

    min_dq  |J dq - v|^2 + w_p |N (dq - k_p (q_post - q))|^2 + lam |dq|^2
    s.t.    -dq_max <= dq <= dq_max                                   (eq. 13)
            q_lo + m <= q + dt dq <= q_hi - m              (eq. 9, joint limits, m = joint_margin_deg)
            grad d_ij . dq >= -xi (d_ij - d_s) / (d_i - d_s)   every pair with d_ij < d_i

* **End-effector task.** ``J`` (3, 4) the end-effector Jacobian, ``v = [p(t+dt) - p(t)]/dt
  + c / dt`` the feed-forward of the moving reference plus the correction
  ``c = g (p(t) - ee)``, ``g`` the fraction of the error removed per period
  (``position_gain``; per sub-step ``1 - (1 - g)^(1/n)``), capped at ``max_correction_m``
  per period.
* **Posture task** in the null space of the end-effector task: ``N = I - J^+ J`` (the
  damped pseudo-inverse of the baseline), ``q_post`` the run's start posture (collision-free
  and within the joint limits by construction), weight ``w_p = posture_weight``. Restricted
  to ``N`` it does not bias the end-effector: without active constraints the optimum is
  ``J^+ v + N k_p (q_post - q)`` up to ``lam``.
* **Collision avoidance** (Faverjon & Tournassoud's velocity damper): for every link capsule
  (links 2-4, radius ``link_radius``) and obstacle sphere with surface distance ``d``
  below the influence distance ``d_i``,

      d_dot = n^T J_p dq >= -xi (d - d_s) / (d_i - d_s)

  with ``n^T J_p`` the gradient of ``d`` at the closest point
  (:func:`~nmpc.controller.geometry.clearances_jac`), ``xi = damper_speed`` and the
  security distance ``d_s = min_clearance + safety_margin_m``. Over one step of ``dt`` the
  first-order clearance change ``dt d_dot`` then removes at most the fraction
  ``gamma = min(1, xi dt / (d_i - d_s))`` of the gap to ``d_s``; ``xi`` is reduced to
  ``gamma = 1`` when ``dt`` is long so that the discrete step cannot jump past ``d_s``.
  A pair already inside ``d_s`` must move away.
* **Inner loop.** With ``inner_rate_hz > 0`` (default 20 Hz) the controller solves
  ``n = ceil(Ts inner_rate_hz)`` QPs of ``dt = Ts / n`` (a rate independent of ``Ts``)
  while integrating its own kinematic model ``q <- q + dt dq``, and commands the mean
  velocity ``(q_n - q_0) / Ts``, held for ``Ts`` like every input of the loop. At the
  paper's Ts = 0.5 s one linearised QP misses the reference at ``t + Ts`` by millimetres
  (the joint-space chord is curved in Cartesian space); the sub-steps land on it.
* **Failure.** If the QP is infeasible (constraints that contradict each other, e.g. an
  obstacle pressing the arm against a joint limit), it is solved again with the collision
  rows softened by a slack (weight ``1e6``) and the step is logged as a fallback; if that
  fails too the command is zero velocity (the servo holds the arm).

Two backends (``[qpik] backend``), the same QP to rounding:

* ``pink`` (default): the SPEC's DH chain in Pinocchio, link capsules and obstacle spheres in
  coal, the QP assembled by ``pin-pink`` (:mod:`nmpc.controller.qpik_pink`);
* ``qpsolvers``: the QP assembled here on :mod:`nmpc.controller.geometry`.

Both are solved by ``qpsolvers`` (DAQP by default, ProxQP optional).
``benchmarks/qpik_backend.py`` measures their agreement (joint trajectories to 1e-13 deg)
and cost (the same CPU time per QP).

**Limitation (measured on random layouts, ``benchmarks/qpik_layouts.py``).** The controller
is reactive and local: the hard constraints keep every link off every obstacle, but where
the posture family it is in is blocked (the feasible branch needs the wrist flipped before
the obstacle is reached), it stops at the security distance and the end-effector falls
behind until the reference comes back into reach; no planner looks ahead.
All angles in rad, lengths in m, times in s, voltages in V.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from nmpc import NmpcError
from nmpc.controller.baseline import MotorServo, damped_pinv
from nmpc.controller.geometry import (
    Arm,
    Spheres,
    clearances,
    clearances_jac,
    end_effector,
    end_effector_jac,
)
from nmpc.controller.kinds import ControlStep
from nmpc.controller.path import Reference

if TYPE_CHECKING:
    from nmpc.controller.qpik_pink import PinkQp
    from nmpc.workflows.schema import QpikConfig, Workflow

__all__ = ["QpIkController", "QpIkResult", "QpStep", "SLACK_WEIGHT", "MAX_SUBSTEPS", "substeps"]

MAX_SUBSTEPS = 100
"""Most QPs per control period."""


def substeps(Ts: float, inner_rate_hz: float) -> int:
    """QPs per control period of ``Ts`` [s]: ``ceil(Ts inner_rate_hz)``, 1 for rate 0, at most
    :data:`MAX_SUBSTEPS`."""
    if inner_rate_hz <= 0.0:
        return 1
    return int(min(MAX_SUBSTEPS, max(1, np.ceil(Ts * inner_rate_hz - 1e-9))))


SLACK_WEIGHT = 1e6
"""Penalty [s^2/m^2 per (m/s)^2 of slack] on a softened collision row (the fallback QP)."""


def _qpsolvers() -> Any:
    try:
        import qpsolvers
    except ImportError:  # pragma: no cover - the extra is installed in CI
        raise NmpcError(
            "controller qpik needs qpsolvers and a QP solver: pip install 'nmpc-arm[qpik]'"
        ) from None
    return qpsolvers


@dataclass(frozen=True)
class QpStep:
    """One QP solve: ``dq`` (4,) [rad/s], its objective, whether it needed the slack,
    the number of active collision rows and the smallest clearance [m] at the posture."""

    dq: np.ndarray
    objective: float
    relaxed: bool
    failed: bool
    n_collision_rows: int
    clearance: float


@dataclass(kw_only=True)
class QpIkResult(ControlStep):
    """One control step: the fields the closed loop reads, plus the controller's internals.

    ``cost`` is the QP objective of the first sub-step [m^2/s^2]; ``iterations`` the
    number of QPs solved; ``status`` is ``"infeasible"`` when a hard QP had no solution and
    the softened one was used, ``"fallback"`` when that failed too (zero velocity);
    ``fallback`` is set in both cases (the loop logs it as a solver fallback).
    """

    dq_cmd: np.ndarray = field(default_factory=lambda: np.zeros(4))  # (4,) [rad/s]
    collision_rows: int = 0  # collision constraints of the first sub-step [-]


class QpIkController:
    """QP differential IK with velocity-damper collision constraints (see module doc).

    Parameters
    ----------
    wf : Workflow
        Uses ``Ts``, ``plant`` (link lengths, motor constants), ``controller``
        (``link_radius``, ``min_clearance``, ``dq_max_deg_s``, ``V_max``), the joint
        limits, ``obstacles`` and ``[qpik]``.
    path : Reference
        Anything with ``reference(t)`` -> (3,) [m].
    q_posture : (4,) rad, optional
        Posture of the posture task; default: the workflow's start posture.
    cfg : QpikConfig, optional
        Default: ``wf.qpik``.
    """

    def __init__(
        self,
        wf: Workflow,
        path: Reference,
        q_posture: np.ndarray | None = None,
        cfg: QpikConfig | None = None,
    ) -> None:
        self._qp = _qpsolvers()
        self.cfg = cfg or wf.qpik
        c = self.cfg
        if c.solver not in self._qp.available_solvers:
            raise NmpcError(
                f"qpik solver {c.solver!r} is not installed (available: "
                f"{', '.join(self._qp.available_solvers) or 'none'}): pip install 'nmpc-arm[qpik]'"
            )
        if not isinstance(path, Reference):
            raise NmpcError("qpik: the path must provide reference(t)")
        self._ref = path.reference
        self.Ts = float(wf.Ts)
        self.substeps = substeps(self.Ts, c.inner_rate_hz)
        self.dt = self.Ts / self.substeps
        self.arm = Arm.from_config(wf.plant, wf.controller.link_radius)
        self.obstacles = Spheres.from_config(wf.obstacles)
        self.servo = MotorServo(wf)
        self.dq_max = float(np.deg2rad(wf.controller.dq_max_deg_s))
        lo, hi = wf.joint_limits_deg()
        m = np.radians(c.joint_margin_deg)
        self.q_lo, self.q_hi = np.radians(np.asarray(lo)) + m, np.radians(np.asarray(hi)) - m
        self.d_s = float(wf.controller.min_clearance + c.safety_margin_m)
        self.d_i = self.d_s + float(c.influence_band_m)
        # the fraction of the gap to d_s that one step may close, at most 1
        self.gamma = min(1.0, c.damper_speed * self.dt / (self.d_i - self.d_s))
        self.gain_per_substep = 1.0 - (1.0 - c.position_gain) ** (1.0 / self.substeps)
        if q_posture is None:
            from nmpc.controller.geometry import start_posture

            q_posture = start_posture(wf)
        self.q_posture = np.asarray(q_posture, dtype=float).reshape(4)
        self._pink: PinkQp | None = None
        if c.backend == "pink":
            from nmpc.controller.qpik_pink import PinkQp

            self._pink = PinkQp(
                wf,
                self.q_posture,
                q_limits=(self.q_lo, self.q_hi),
                posture_weight=c.posture_weight,
                posture_gain=c.posture_gain,
                damping=c.damping,
                d_s=self.d_s,
                d_i=self.d_i,
                damper_rate=self.gamma / self.dt,
            )
        self.reset()

    def reset(self, *_: Any) -> None:
        """Forget the servo's integral state, the mass estimate and the last command."""
        self.servo.reset()

    @property
    def Kv(self) -> float:
        """Steady-state motor gain [V s/rad] (see :class:`~nmpc.controller.baseline.MotorServo`)."""
        return self.servo.Kv

    # -- the QP ------------------------------------------------------------------
    def collision_rows(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """``G`` (r, 4), ``h`` (r,) of the velocity dampers ``G dq <= h`` [m/s] of the pairs
        within ``d_i``, and the smallest clearance at ``q`` [m] (+inf without obstacles)."""
        if len(self.obstacles) == 0:
            return np.zeros((0, 4)), np.zeros(0), float("inf")
        d, dd = clearances_jac(q, self.obstacles, self.arm)  # (3, M), (3, M, 4)
        d, dd = d.reshape(-1), dd.reshape(-1, 4)
        near = d < self.d_i
        # d_dot >= -gamma (d - d_s) / dt   <=>   -grad d . dq <= gamma (d - d_s) / dt
        return -dd[near], self.gamma * (d[near] - self.d_s) / self.dt, float(d.min())

    def velocity_bounds(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint-velocity bounds (4,) [rad/s]: ``dq_max`` and the joint limits over ``dt``
        (a joint beyond a limit is allowed, up to ``dq_max``, only back towards it)."""
        lb = np.maximum(-self.dq_max, (self.q_lo - q) / self.dt)
        ub = np.minimum(self.dq_max, (self.q_hi - q) / self.dt)
        lb = np.minimum(lb, self.dq_max)
        ub = np.maximum(ub, -self.dq_max)
        return lb, np.maximum(ub, lb)

    def task_velocity(
        self, t: float, q: np.ndarray, gain: float, ee: np.ndarray | None = None
    ) -> np.ndarray:
        """End-effector velocity (3,) [m/s] the task asks for over ``[t, t + dt]``
        (``ee``: the end-effector at ``q`` when already known)."""
        ee = end_effector(q, self.arm) if ee is None else ee
        p_now = np.asarray(self._ref(t), dtype=float)
        p_next = np.asarray(self._ref(t + self.dt), dtype=float)
        corr = gain * (p_now - ee)
        cap = self.cfg.max_correction_m * self.dt / self.Ts
        n = float(np.linalg.norm(corr))
        if n > cap:
            corr *= cap / n
        return (p_next - p_now + corr) / self.dt

    def _own_problem(self, q: np.ndarray, v: np.ndarray, J: np.ndarray) -> tuple[Any, ...]:
        """The QP in ``dq`` on the project's kinematics: ``P, f, G, h, lb, ub``."""
        c = self.cfg
        N = np.eye(4) - damped_pinv(J) @ J
        NtN = N.T @ N
        v_post = c.posture_gain * (self.q_posture - q)
        P = J.T @ J + c.posture_weight * NtN + c.damping * np.eye(4)
        f = -(J.T @ v + c.posture_weight * NtN @ v_post)
        G, h, dmin = self.collision_rows(q)
        lb, ub = self.velocity_bounds(q)
        return P, f, G, h, lb, ub, dmin

    def solve(self, t: float, q: np.ndarray, gain: float | None = None) -> QpStep:
        """The QP of one (sub-)step at time ``t`` [s] and posture ``q`` [rad]."""
        q = np.asarray(q, dtype=float).reshape(4)
        gain = self.gain_per_substep if gain is None else gain
        G_hard: np.ndarray | None = None
        h_hard: np.ndarray | None = None
        lb: np.ndarray | None = None
        ub: np.ndarray | None = None
        if self._pink is not None:
            pk = self._pink
            pk.update(q)
            ee, J = pk.end_effector(), pk.ee_jacobian()
            v = self.task_velocity(t, q, gain, ee=ee)
            prob, nb = pk.problem(ee + v * self.dt, self.dt)
            P, f = prob.P, prob.q
            G_all = np.zeros((0, 4)) if prob.G is None else prob.G
            h_all = np.zeros(0) if prob.h is None else prob.h
            G_hard, h_hard = G_all[: len(h_all) - nb], h_all[: len(h_all) - nb]
            d = pk.distances()
            near = d < self.d_i
            # the barrier rows of the pairs beyond d_i are inactive: leave them out
            G_soft, h_soft = G_all[len(h_all) - nb :][near], h_all[len(h_all) - nb :][near]
            dmin = float(d.min()) if len(d) else float("inf")
            scale, slack_weight = self.dt, SLACK_WEIGHT * self.dt**2  # x = Delta q = dt dq
        else:
            ee, J = end_effector_jac(q, self.arm)
            v = self.task_velocity(t, q, gain, ee=ee)
            P, f, G_soft, h_soft, lb, ub, dmin = self._own_problem(q, v, J)
            scale, slack_weight = 1.0, SLACK_WEIGHT
        G = G_soft if G_hard is None else np.vstack([G_hard, G_soft])
        h = h_soft if h_hard is None else np.concatenate([h_hard, h_soft])
        x = self._qp.solve_qp(
            P, f, G if len(h) else None, h if len(h) else None, lb=lb, ub=ub, solver=self.cfg.solver
        )
        relaxed = failed = False
        if x is None and len(h_soft):
            x = self._solve_relaxed(P, f, G_hard, h_hard, G_soft, h_soft, lb, ub, slack_weight)
            relaxed = True
        if x is None or not np.all(np.isfinite(x)):
            x, failed = np.zeros(4), True
        dq = np.asarray(x, dtype=float) / scale
        r = J @ dq - v
        return QpStep(dq, float(0.5 * r @ r), relaxed, failed, int(len(h_soft)), dmin)

    def _solve_relaxed(
        self,
        P: np.ndarray,
        f: np.ndarray,
        G_hard: np.ndarray | None,
        h_hard: np.ndarray | None,
        G: np.ndarray,
        h: np.ndarray,
        lb: np.ndarray | None,
        ub: np.ndarray | None,
        slack_weight: float,
    ) -> np.ndarray | None:
        """The QP with a slack ``s >= 0`` per collision row: ``G x - s <= h``; the hard rows
        ``G_hard x <= h_hard`` and the bounds stay."""
        r, n = len(h), P.shape[0]
        Pz = np.zeros((n + r, n + r))
        Pz[:n, :n] = P
        Pz[n:, n:] = slack_weight * np.eye(r)
        Gz = np.hstack([G, -np.eye(r)])
        hz = h
        if G_hard is not None and h_hard is not None and len(h_hard):
            Gz = np.vstack([np.hstack([G_hard, np.zeros((len(h_hard), r))]), Gz])
            hz = np.concatenate([h_hard, h])
        lo = np.concatenate([np.full(n, -np.inf) if lb is None else lb, np.zeros(r)])
        hi = np.concatenate([np.full(n, np.inf) if ub is None else ub, np.full(r, np.inf)])
        x = self._qp.solve_qp(
            Pz, np.concatenate([f, np.zeros(r)]), Gz, hz, lb=lo, ub=hi, solver=self.cfg.solver
        )
        return None if x is None else np.asarray(x[:n], dtype=float)

    # -- the loop interface -----------------------------------------------------
    def plan(self, t: float, q: np.ndarray) -> tuple[np.ndarray, list[QpStep]]:
        """Joint velocity (4,) [rad/s] to hold over ``[t, t + Ts]`` and the sub-step QPs."""
        qi = np.asarray(q, dtype=float).reshape(4).copy()
        steps = []
        for i in range(self.substeps):
            s = self.solve(t + i * self.dt, qi)
            steps.append(s)
            qi = qi + self.dt * s.dq
        q0 = np.asarray(q, dtype=float).reshape(4)
        return (qi - q0) / self.Ts, steps

    def step(self, t: float, q: np.ndarray, dq: np.ndarray) -> QpIkResult:
        """Voltages (4,) [V] for the measurement ``q`` [rad], ``dq`` [rad/s] at time ``t`` [s]."""
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float).reshape(4)
        if not np.all(np.isfinite(q)):
            raise NmpcError("qpik: non-finite joint measurement")
        dq_cmd, steps = self.plan(t, q)
        V = self.servo.voltages(q, dq, dq_cmd)
        relaxed = any(s.relaxed for s in steps)
        failed = any(s.failed for s in steps)
        status = "fallback" if failed else ("infeasible" if relaxed else "ok")
        why = "infeasible QP, zero velocity" if failed else ""
        if relaxed and not failed:
            why = "infeasible QP, collision rows relaxed"
        return QpIkResult(
            V=V,
            cost=steps[0].objective,
            status=status,
            iterations=len(steps),
            solve_time_s=time.perf_counter() - t0,
            solver_status=why,
            fallback=relaxed or failed,
            predicted_q=None,
            dq_cmd=dq_cmd,
            collision_rows=steps[0].n_collision_rows,
        )

    def min_clearance(self, q: np.ndarray) -> float:
        """Smallest capsule-sphere surface distance at ``q`` [m] (+inf without obstacles)."""
        if len(self.obstacles) == 0:
            return float("inf")
        return float(clearances(np.asarray(q, dtype=float), self.obstacles, self.arm).min())
