"""The NMPC block: measurement (t, q, dq) -> joint voltages (paper §3, §5).

Decision variables are the voltages V(k..k+Nc-1) (``Nc * 4`` values, volts);
V(k+Nc..k+Np-1) repeat the last one. Each step predicts the Np postures with the
current :class:`~nmpc.controller.predictors.Predictor`, minimises cost eq. 10
subject to eq. 12-13 and the hard clearance (:mod:`nmpc.controller.cost`) with
the dedicated SQP or SLSQP (:mod:`nmpc.controller.solver`), warm-started from
the last solution shifted by one step, and applies V(k).

A solve that raises, returns non-finite values or fails in the QP never
propagates: the block applies a safe input instead (the last good solution
shifted by one step, clipped; before any good solution a velocity-damping
input), sets ``fallback`` and counts it in :attr:`NMPC.fallbacks`.

``predictor`` is a plain attribute: the online learner's loop assigns the
updated predictor between steps.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING

import numpy as np

from nmpc import NmpcError
from nmpc.controller.cost import CostEval, NmpcCost
from nmpc.controller.fastpred import FastPredictor
from nmpc.controller.geometry import Arm, Spheres, link_points
from nmpc.controller.kinds import ControlStep
from nmpc.controller.path import Reference
from nmpc.controller.predictors import Predictor
from nmpc.controller.solver import (
    RtiPhases,
    SolveResult,
    compiled_rti,
    compiled_sqp,
    solve_rti,
    solve_slsqp,
    solve_sqp,
)

if TYPE_CHECKING:
    from nmpc.workflows.schema import ControllerConfig, Obstacle

__all__ = ["StepResult", "NMPC"]


@dataclass(kw_only=True)
class StepResult(ControlStep):
    """What one control step decided and predicted.

    ``V`` (4,) [V] is applied now; ``status`` is ``"ok"`` (solution used, constraints
    met), ``"infeasible"`` (solution used, predicted constraint violation
    ``max_violation`` > 1e-6) or ``"fallback"`` (safe input; ``solver_status`` says
    why). ``predicted_q`` (4,) is the one-step prediction q(k+1) [rad]; ``q_pred``,
    ``dq_pred`` (Np, 4), ``ee_pred``, ``ref`` (Np, 3) [m], ``D_P`` and the true-min
    ``D_O`` (Np,) [m] are the horizon at the solution.
    """

    V_seq: np.ndarray
    converged: bool
    max_violation: float
    q_pred: np.ndarray | None
    dq_pred: np.ndarray | None
    ee_pred: np.ndarray | None
    ref: np.ndarray
    D_P: np.ndarray | None
    D_O: np.ndarray | None


class NMPC:
    """Neuro-NMPC (or oracle-NMPC) for path tracking with obstacle avoidance.

    Parameters
    ----------
    cfg : ControllerConfig
        Horizons, weights, bounds, solver.
    path : Reference, i.e. anything with ``reference(t)`` -> (..., 3) [m]
        The moving reference point.
    obstacles : Spheres or sequence of workflow ``Obstacle`` entries
    predictor : Predictor
        Must have ``Ts`` equal to ``Ts``.
    Ts : float
        Sampling time [s].
    arm : Arm, optional
        Kinematics (link lengths) known to the controller; default the SPEC lengths
        with ``cfg.link_radius``.

    With a one-hidden-layer :class:`~nmpc.controller.fastpred.FastPredictor` (and numba
    installed), each solver evaluation is one compiled call (:meth:`NmpcCost.fused
    <nmpc.controller.cost.NmpcCost.fused>`, loaded or compiled when the controller is
    built); set ``use_kernels = False`` for the numpy path (same results to rounding).
    """

    def __init__(
        self,
        cfg: ControllerConfig,
        path: Reference,
        obstacles: Spheres | Sequence[Obstacle],
        predictor: Predictor,
        Ts: float,
        arm: Arm | None = None,
    ):
        if not (isinstance(Ts, (int, float)) and Ts > 0 and math.isfinite(Ts)):
            raise NmpcError("Ts must be a positive number of seconds")
        self.cfg = cfg
        self.Ts = float(Ts)
        self.Np = int(cfg.Np)
        self.Nc = int(cfg.Nc)
        self.arm = arm if arm is not None else Arm(link_radius=float(cfg.link_radius))
        self.obstacles = (
            obstacles if isinstance(obstacles, Spheres) else Spheres.from_config(list(obstacles))
        )
        if not isinstance(path, Reference):
            raise NmpcError("the path must provide reference(t)")
        self._ref = path.reference
        self.path = path
        self.cost = NmpcCost(cfg, self.arm, self.obstacles)
        vmax = np.full(4, float(cfg.V_max))
        if cfg.V_box is not None:
            vmax = np.minimum(vmax, np.asarray(cfg.V_box, dtype=float))
        self.ub = np.tile(vmax, self.Nc)
        self.lb = -self.ub
        self._hold = np.minimum(np.arange(self.Np), self.Nc - 1)
        self.predictor = predictor
        self.use_kernels = True
        self._csqp: tuple[Predictor, Callable | None] | None = None
        self._rti: tuple[Predictor, RtiPhases | None] | None = None
        self._prepared_t: float | None = None
        self._refs_prepared: tuple[np.ndarray, np.ndarray | None] = (np.zeros((0, 3)), None)
        self._solved: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.posture: Callable[[np.ndarray], np.ndarray] | None = None
        """The planned posture ``q_plan(t)`` (..., 4) [rad] of the cost's posture term, or None."""
        self._warm_kernels()
        self.reset()

    def _warm_kernels(self) -> None:
        """Load (or, the first time, compile) the compiled path now, not in the first step."""
        fused = self.cost.fused(self._predictor, self.Nc)
        if fused is not None:
            z4, ref, u = np.zeros(4), np.zeros((self.Np, 3)), np.zeros(4 * self.Nc)
            fused(z4, z4, ref, u, True)
            solve = self._compiled_solver() if self.cfg.solver in ("sqp", "rti") else None
            if solve is not None:
                solve(z4, z4, ref, u, self.lb, self.ub, max_iter=1)
            phases = self._rti_phases()
            if phases is not None and phases.prepare(z4, z4, ref, u, self.lb, self.ub):
                phases.feedback(z4, z4)

    @property
    def predictor(self) -> Predictor:
        """The prediction model used from the next step on."""
        return self._predictor

    @predictor.setter
    def predictor(self, p: Predictor) -> None:
        if abs(float(p.Ts) - self.Ts) > 1e-9 * self.Ts:
            raise NmpcError(
                f"predictor sampling time {p.Ts} s differs from the controller's Ts = {self.Ts} s"
            )
        self._predictor = p

    def reset(self, q: np.ndarray | None = None, dq: np.ndarray | None = None) -> None:
        """Forget the warm start and the counters (``q``, ``dq`` accepted for the common interface)."""
        self._u_prev = np.zeros(4 * self.Nc)
        self._u_good: np.ndarray | None = None
        self._f_prev = math.inf
        self.restarts = 0
        self.relinearisations = 0
        self.steps = 0
        self.fallbacks = 0
        self._q_next_pred: np.ndarray | None = None
        self._dq_next_pred: np.ndarray | None = None
        self._prepared_t = None
        if self._rti is not None and self._rti[1] is not None:
            self._rti[1].discard()
        self._tube_errors: list[float] = []
        self._joint_errors: list[np.ndarray] = []
        self._velocity_errors: list[float] = []
        self.clearance_margin = 0.0
        self.joint_margin = np.zeros(4)
        self.velocity_margin = 0.0
        self.cost.set_clearance_margin(0.0)
        self.cost.set_joint_margin(self.joint_margin)
        self.cost.set_velocity_margin(0.0)

    def _update_tube(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """The safety tube: while the model is wrong, the clearance of its predictions does
        not protect the real arm, so the hard clearance bound grows with the recent one-step
        prediction error ``e`` of the link points (the largest over the last ``tube_window``
        steps): margin = min(tube_gain * e, tube_max_m). ``tube_gain = 0`` turns it off."""
        c = self.cfg
        if self._q_next_pred is None:
            return
        if c.joint_tube_gain > 0.0:
            self._update_joint_tube(q)
        if c.velocity_tube_gain > 0.0 and dq is not None and self._dq_next_pred is not None:
            self._update_velocity_tube(dq)
        if c.tube_gain <= 0.0:
            return
        e = float(
            np.max(
                np.linalg.norm(
                    link_points(self._q_next_pred, self.arm) - link_points(q, self.arm), axis=-1
                )
            )
        )
        self._tube_errors.append(e if math.isfinite(e) else c.tube_max_m)
        del self._tube_errors[: -c.tube_window]
        margin = min(c.tube_gain * max(self._tube_errors), c.tube_max_m)
        if margin != self.clearance_margin:
            self.clearance_margin = margin
            self.cost.set_clearance_margin(margin)

    def _update_joint_tube(self, q: np.ndarray) -> None:
        """The joint-limit tube (ours): the joint-position bounds on the predictions are
        tightened per joint by ``joint_tube_gain`` times the joint's recent one-step
        prediction error (the largest over the last ``tube_window`` steps), at most
        ``joint_tube_max_deg``: the real joint, which the model mispredicts by about that
        much, then stays inside the bounds the metrics count against."""
        c = self.cfg
        assert self._q_next_pred is not None
        e = np.abs(self._q_next_pred - q)
        cap = math.radians(c.joint_tube_max_deg)
        self._joint_errors.append(np.where(np.isfinite(e), e, cap))
        del self._joint_errors[: -c.tube_window]
        margin = np.minimum(c.joint_tube_gain * np.max(self._joint_errors, axis=0), cap)
        if not np.array_equal(margin, self.joint_margin):
            self.cost.set_joint_margin(margin)
            self.joint_margin = self.cost.joint_margin

    def _update_velocity_tube(self, dq: np.ndarray) -> None:
        """The velocity tube (ours): the joint-velocity bound on the predictions (eq. 13) is
        lowered by ``velocity_tube_gain`` times the recent one-step velocity prediction error
        (the largest over the joints and the last ``tube_window`` steps), at most
        ``velocity_tube_max_deg_s``: the bound holds on the predictions, so while the model
        errs the real joints, mispredicted by about that much, stay under it."""
        c = self.cfg
        assert self._dq_next_pred is not None
        e = float(np.max(np.abs(self._dq_next_pred - dq)))
        cap = math.radians(c.velocity_tube_max_deg_s)
        self._velocity_errors.append(e if math.isfinite(e) else cap)
        del self._velocity_errors[: -c.tube_window]
        margin = min(c.velocity_tube_gain * max(self._velocity_errors), cap)
        if margin != self.velocity_margin:
            self.cost.set_velocity_margin(margin)
            self.velocity_margin = self.cost.velocity_margin

    # -- helpers ---------------------------------------------------------------
    def expand(self, u: np.ndarray) -> np.ndarray:
        """Decision vector (Nc*4,) -> full input sequence (Np, 4) [V]."""
        return u.reshape(self.Nc, 4)[self._hold]

    def _map_jac(self, J: np.ndarray) -> np.ndarray:
        """(Np, 4, Np, 4) d/dV -> (Np, 4, Nc*4) d/du: held steps add up."""
        Nc = self.Nc
        out = np.empty(J.shape[:2] + (Nc, 4))
        out[:, :, : Nc - 1] = J[:, :, : Nc - 1]
        out[:, :, Nc - 1] = J[:, :, Nc - 1 :].sum(axis=2)
        return out.reshape(J.shape[0], 4, 4 * Nc)

    def _shift(self, u: np.ndarray) -> np.ndarray:
        U = u.reshape(self.Nc, 4)
        return np.concatenate([U[1:], U[-1:]]).ravel() if self.Nc > 1 else u.copy()

    def _damping(self, dq: np.ndarray) -> np.ndarray:
        gain = float(self.cfg.V_max) / math.radians(float(self.cfg.dq_max_deg_s))
        return np.clip(-gain * dq, self.lb[:4], self.ub[:4])

    def _solve(
        self,
        evaluate: Callable[[np.ndarray, bool], CostEval],
        u0: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
        ref: np.ndarray,
        q_ref: np.ndarray | None,
    ) -> SolveResult:
        """The step's optimal control problem: ``evaluate(u, jac)`` is the cost and constraints
        of the decision vector ``u`` (4 Nc,) at the measurement ``q``, ``dq`` with the
        references ``ref`` (Np, 3) and the planned postures ``q_ref`` (Np, 4) or None; ``u0``
        is the shifted warm start. This project's SQP, one real-time iteration of it, or SLSQP;
        a subclass may solve the same problem another way (:mod:`nmpc.controller.dompc`)."""
        if self.cfg.solver in ("sqp", "rti") and self.use_kernels:
            solve = self._compiled_solver()
            if solve is not None:  # the same SQP compiled in one call (same results to rounding)
                rti = self.cfg.solver == "rti"
                res, qp, dqp = solve(
                    q,
                    dq,
                    ref,
                    u0,
                    self.lb,
                    self.ub,
                    q_ref,
                    max_iter=int(self.cfg.max_iter),
                    tol=float(self.cfg.tol),
                    rti=rti,
                    hess_floor=float(self.cfg.rti_hessian_floor) if rti else 1e-8,
                )
                self._solved = (res.u, qp, dqp)
                return res
        if self.cfg.solver == "rti":
            return solve_rti(
                evaluate,
                u0,
                self.lb,
                self.ub,
                tol=float(self.cfg.tol),
                hess_floor=float(self.cfg.rti_hessian_floor),
            )
        solver = (
            solve_slsqp
            if self.cfg.solver == "slsqp"
            else partial(solve_sqp, secant=not self._exact_hessian())
        )
        return solver(
            evaluate, u0, self.lb, self.ub, max_iter=int(self.cfg.max_iter), tol=float(self.cfg.tol)
        )

    def _exact_hessian(self) -> bool:
        """Whether the solver's Hessian is the exact one (``[controller] sqp_hessian =
        "exact"`` with one-hidden-layer nets; other predictors keep Gauss-Newton)."""
        pred = self._predictor
        return (
            self.cfg.sqp_hessian == "exact"
            and isinstance(pred, FastPredictor)
            and pred.kernel_params is not None
        )

    def _restart(
        self,
        evaluate: Callable[[np.ndarray, bool], CostEval],
        res: SolveResult,
        q: np.ndarray,
        dq: np.ndarray,
        ref: np.ndarray,
        q_ref: np.ndarray | None,
    ) -> SolveResult:
        """``[controller] restart_cost_ratio``: the step's problem solved again from the
        velocity-damping input held over the control horizon; the better of the two optima
        (feasible before infeasible, then the lower cost)."""
        first = (res, self._solved)
        u1 = np.clip(np.tile(self._damping(dq), self.Nc), self.lb, self.ub)
        alt = self._solve(evaluate, u1, q, dq, ref, q_ref)
        self.restarts += 1

        def key(r: SolveResult) -> tuple[bool, float]:
            f = r.f if math.isfinite(r.f) else math.inf
            return (not r.max_violation <= 1e-6, f)

        if key(alt) < key(res):
            return alt
        res, self._solved = first
        return res

    def _compiled_solver(self):
        """:func:`~nmpc.controller.solver.compiled_sqp` for the current predictor (kept while
        the predictor object is the same), or None."""
        pred = self._predictor
        cached = self._csqp
        if cached is None or cached[0] is not pred:
            cached = self._csqp = (pred, compiled_sqp(self.cost, pred, self.Nc))
        return cached[1]

    # -- the step --------------------------------------------------------------
    def _rti_phases(self) -> RtiPhases | None:
        """The split real-time iteration (``[controller] rti_prepare``) for the current
        predictor, or None (not asked for, or no compiled evaluation)."""
        c = self.cfg
        if not (c.solver == "rti" and c.rti_prepare and self.use_kernels):
            return None
        if type(self)._solve is not NMPC._solve:  # a subclass solves another way (do-mpc)
            return None
        pred = self._predictor
        cached = self._rti
        if cached is None or cached[0] is not pred:
            cached = self._rti = (pred, compiled_rti(self.cost, pred, self.Nc))
            self._prepared_t = None
        return cached[1]

    def _references(self, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """The horizon's reference points (Np, 3) and planned postures (Np, 4) or None, for
        the measurement at ``t``."""
        tt = t + self.Ts * np.arange(1, self.Np + 1)
        ref = np.asarray(self._ref(tt), dtype=float)
        q_ref = None
        if self.posture is not None and self.cfg.posture_weight > 0.0:
            q_ref = np.ascontiguousarray(self.posture(tt), dtype=float)
        return ref, q_ref

    def step(self, t: float, q: np.ndarray, dq: np.ndarray) -> StepResult:
        """Voltages for the measurement ``q`` [rad], ``dq`` [rad/s] at time ``t`` [s]. Never raises
        on a solver failure (falls back, see the module docstring)."""
        q = np.asarray(q, dtype=float).reshape(4)
        dq = np.asarray(dq, dtype=float).reshape(4)
        phases = self._rti_phases()
        if phases is not None:
            return self._step_split(phases, t, q, dq)
        self._update_tube(q, dq)
        self._q_next_pred = self._dq_next_pred = None
        ref, q_ref = self._references(t)
        pred = self._predictor
        last: dict[str, np.ndarray] = {}
        fused = self.cost.fused(pred, self.Nc) if self.use_kernels else None
        held_jac = getattr(pred, "rollout_jac_held", None)
        exact = fused is None and self._exact_hessian()

        def evaluate(u: np.ndarray, jac: bool):
            if fused is not None:  # compiled rollout + cost, same results
                ev, qp, dqp = fused(q, dq, ref, u, jac, q_ref)
                last["u"], last["q"], last["dq"] = u, qp, dqp
                return ev
            V = self.expand(u)
            if jac and held_jac is not None:  # derivatives w.r.t. u directly (the oracle)
                qp, dqp, dQu, dDu = held_jac(q, dq, V, self.Nc)
                ev = self.cost.evaluate(qp, dqp, ref, dQu, dDu, q_ref=q_ref)
            elif jac:
                qp, dqp, dQ, dD = pred.rollout_jac(q, dq, V)
                dQu = self._map_jac(dQ)
                ev = self.cost.evaluate(qp, dqp, ref, dQu, self._map_jac(dD), q_ref=q_ref)
                if exact:
                    assert isinstance(pred, FastPredictor)
                    ev.hess = self.cost.exact_hessian(
                        pred, q, dq, V, qp, dQu, ref, self._hold, q_ref
                    )
            else:
                qp, dqp = pred.rollout(q, dq, V)
                ev = self.cost.evaluate(qp, dqp, ref, q_ref=q_ref)
            last["u"], last["q"], last["dq"] = u, qp, dqp
            return ev

        lb, ub = self.lb, self.ub
        u0 = np.clip(self._shift(self._u_prev), lb, ub)
        t0 = time.perf_counter()
        res: SolveResult | None = None
        reason = ""
        try:
            res = self._solve(evaluate, u0, q, dq, ref, q_ref)
            ratio = float(self.cfg.restart_cost_ratio)
            fp = self._f_prev
            if ratio > 0.0 and self.cfg.solver != "rti" and res.f > fp + (ratio - 1.0) * abs(fp):
                res = self._restart(evaluate, res, q, dq, ref, q_ref)
            if not (np.all(np.isfinite(res.u)) and math.isfinite(res.f)):
                reason = "non_finite"
            elif res.status in ("qp_failed", "non_finite"):
                reason = res.status
        except Exception as err:  # a broken model or solver must not stop the loop
            reason = f"error: {type(err).__name__}: {err}"
        solve_time = time.perf_counter() - t0
        self.steps += 1
        if reason:
            return self._fallback(
                dq, ref, reason, res.iterations if res is not None else 0, solve_time
            )
        assert res is not None
        u = res.u
        self._f_prev = float(res.f)
        solved, self._solved = self._solved, None
        if solved is not None and np.array_equal(solved[0], u):  # the compiled solver's
            last["u"], last["q"], last["dq"] = solved
        elif last.get("u") is None or not np.array_equal(last["u"], u):
            evaluate(u, False)
        return self._result(res, last["q"], last["dq"], ref, solve_time)

    def _fallback(
        self, dq: np.ndarray, ref: np.ndarray, reason: str, iterations: int, solve_time: float
    ) -> StepResult:
        """The safe input after a failed solve (module docstring), counted."""
        lb, ub = self.lb, self.ub
        self.fallbacks += 1
        if self._u_good is not None:
            u = np.clip(self._shift(self._u_good), lb, ub)
            V_seq = u.reshape(self.Nc, 4)
            self._u_good = u
        else:
            V_seq = np.tile(np.clip(self._damping(dq), lb[:4], ub[:4]), (self.Nc, 1))
            u = V_seq.ravel()
        self._u_prev = u
        return StepResult(
            V=V_seq[0].copy(),
            V_seq=V_seq.copy(),
            cost=float("nan"),
            status="fallback",
            solver_status=reason,
            iterations=iterations,
            solve_time_s=solve_time,
            converged=False,
            fallback=True,
            clearance_margin=self.clearance_margin,
            joint_margin_deg=float(np.degrees(self.joint_margin.max())),
            velocity_margin_deg_s=math.degrees(self.velocity_margin),
            max_violation=float("nan"),
            predicted_q=None,
            q_pred=None,
            dq_pred=None,
            ee_pred=None,
            ref=ref,
            D_P=None,
            D_O=None,
        )

    def _result(
        self,
        res: SolveResult,
        qp: np.ndarray,
        dqp: np.ndarray,
        ref: np.ndarray,
        solve_time: float,
        prepare_time: float = 0.0,
    ) -> StepResult:
        """The step's result for the solution ``res`` with its predictions ``qp``, ``dqp``;
        the solution becomes the next warm start."""
        u = res.u
        self._u_prev = u.copy()
        self._u_good = u.copy()
        self._q_next_pred = qp[0].copy()
        self._dq_next_pred = dqp[0].copy()
        V_seq = u.reshape(self.Nc, 4)
        return StepResult(
            V=V_seq[0].copy(),
            V_seq=V_seq.copy(),
            cost=float(res.f),
            status="ok" if res.max_violation <= 1e-6 else "infeasible",
            solver_status=res.status,
            iterations=res.iterations,
            solve_time_s=solve_time,
            prepare_time_s=prepare_time,
            converged=res.converged,
            fallback=False,
            clearance_margin=self.clearance_margin,
            joint_margin_deg=float(np.degrees(self.joint_margin.max())),
            velocity_margin_deg_s=math.degrees(self.velocity_margin),
            max_violation=res.max_violation,
            predicted_q=qp[0].copy(),
            q_pred=qp.copy(),
            dq_pred=dqp.copy(),
            ee_pred=link_points(qp, self.arm)[:, 3].copy(),
            ref=ref,
            D_P=res.ev.D_P.copy(),
            D_O=res.ev.D_O.copy(),
        )

    def _step_split(self, phases: RtiPhases, t: float, q: np.ndarray, dq: np.ndarray) -> StepResult:
        """``[controller] rti_prepare``: the feedback phase on the QP prepared in the step
        before (:class:`~nmpc.controller.solver.RtiPhases`), then, after the input is known,
        the preparation of the next step at the model's prediction of the next state.

        Timed apart: ``solve_time_s`` is the feedback (measurement to input), ``prepare_time_s``
        the evaluation at the applied input (predictions, cost, constraint status for the
        log and the safety tube) and the next preparation. Without a preparation for this
        ``t`` (the first step, after a reset or a fallback, or a new predictor object) both
        phases run now, at the measured state, within ``solve_time_s``. The safety tubes
        are updated with this step's measurement after the feedback, so they act from the
        next step's preparation on: one step later than with the other solvers."""
        c = self.cfg
        t0 = time.perf_counter()
        pt = self._prepared_t
        cold = not (
            pt is not None
            and phases.ready
            and abs(pt - t) <= 1e-9 * (1.0 + abs(t))
            and phases.max_deviation(q) <= math.radians(float(c.rti_relinearise_deg))
        )
        ref, q_ref = self._references(t) if cold else self._refs_prepared
        if cold:
            self.relinearisations += 1
        reason = ""
        u = None
        try:
            if cold and not self._prepare(phases, t, q, dq, ref, q_ref):  # at the measurement
                reason = "non_finite"
            if not reason:
                u = phases.feedback(q, dq)
                if u is None:
                    reason = "qp_failed"
        except Exception as err:  # a broken model or solver must not stop the loop
            reason = f"error: {type(err).__name__}: {err}"
        solve_time = time.perf_counter() - t0
        self.steps += 1
        self._prepared_t = None
        t1 = time.perf_counter()
        fused = self.cost.fused(self._predictor, self.Nc)
        res = None
        if u is not None and fused is not None:
            ev, qp, dqp = fused(q, dq, ref, u, False, q_ref)
            if np.isfinite(ev.f) and np.all(np.isfinite(u)):
                viol = float(np.max(-ev.g, initial=0.0))
                status = "rti_measured" if cold else "rti"  # where it was linearised
                res = SolveResult(u, float(ev.f), ev, status, 1, False, viol)
            else:
                reason = "non_finite"
        self._update_tube(q, dq)
        self._q_next_pred = self._dq_next_pred = None
        if res is None:
            return self._fallback(dq, ref, reason or "non_finite", 0, solve_time)
        out = self._result(res, qp, dqp, ref, solve_time)
        # the next step's preparation, at the model's one-step prediction of its state; a
        # failure there leaves the next step to prepare at its measurement
        try:
            self.prepare(t + self.Ts, qp[0], dqp[0])
        except Exception:  # the input of this step is decided already
            self._prepared_t = None
        out.prepare_time_s = time.perf_counter() - t1
        return out

    def prepare(self, t: float, q_pred: np.ndarray, dq_pred: np.ndarray) -> bool:
        """``[controller] rti_prepare``: prepare the step at time ``t`` [s] for the predicted
        state ``q_pred`` [rad], ``dq_pred`` [rad/s] from the last solution shifted (what
        :meth:`step` does after each input; public for benchmarks and for a caller with a
        better prediction of the next state). Returns whether a QP is prepared (False
        without the split real-time iteration, or where the evaluation was not finite)."""
        phases = self._rti_phases()
        self._prepared_t = None
        if phases is None:
            return False
        return self._prepare(phases, t, q_pred, dq_pred, *self._references(t))

    def _prepare(
        self,
        phases: RtiPhases,
        t: float,
        q_pred: np.ndarray,
        dq_pred: np.ndarray,
        ref: np.ndarray,
        q_ref: np.ndarray | None,
    ) -> bool:
        """:meth:`prepare` with the step's references ``ref``, ``q_ref`` (:meth:`_references`)."""
        self._prepared_t = None
        u = np.clip(self._shift(self._u_prev), self.lb, self.ub)
        q_pred = np.asarray(q_pred, dtype=float).reshape(4)
        dq_pred = np.asarray(dq_pred, dtype=float).reshape(4)
        floor = float(self.cfg.rti_hessian_floor)
        if not phases.prepare(q_pred, dq_pred, ref, u, self.lb, self.ub, q_ref, floor):
            return False
        self._prepared_t = float(t)
        self._refs_prepared = (ref, q_ref)
        return True
