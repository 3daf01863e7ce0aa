"""do-mpc as an NMPC peer: controller kind ``dompc`` (the ``dompc`` extra:
``pip install 'nmpc-arm[dompc]'``).

The optimal control problem of :class:`~nmpc.controller.nmpc.NMPC` — cost eq. 10, horizon Np,
control horizon Nc, voltage, joint-velocity and joint-position bounds, the hard link–obstacle
clearance on every prediction, the safety tubes — formulated in `do-mpc
<https://www.do-mpc.com>`_ and solved by its IPOPT:

* **Model**: ``do_mpc.model.Model('discrete')``, states ``q``, ``dq`` (4 each), input ``V``
  (4); the right-hand side is one step of the four trained MLPs as CasADi expressions
  (:func:`~nmpc.controller.transcription.ca_step`), the weights constants. The weights are
  frozen: do-mpc has no online learning, so this is the peer of ``frozen``, not ``neuro``.
* **Time-varying parameters** (do-mpc's ``tvp``), per stage k = 0..Np: the reference point
  r(t + k Ts), a stage weight w_k (0 at k = 0, else 1), the clearance bound
  (``min_clearance`` + the safety tube's margin) and, with ``posture_weight`` > 0, the
  planned posture and its weight.
* **Objective**: ``lterm = w_k ψ(x_k)``, ``mterm = ψ(x_Np)``, ψ the stage cost of eq. 10
  (and the posture term). do-mpc sums its stage cost over x_0..x_{Np-1} and adds the
  terminal cost at x_Np; eq. 10 sums over the predictions x_1..x_Np, and w_0 = 0 drops the
  measured state's term, so the two objectives are equal. No input-rate term (do-mpc's
  ``rterm`` left at 0).
* **Bounds**: V through ``mpc.bounds``; dq and q as state bounds through ``mpc.bounds`` with
  ``use_terminal_bounds``: do-mpc bounds x_1..x_Np and never the measured x_0, the rows ours
  has. The joint-limit tube moves the q bounds between steps.
* **Clearance**: ``set_nl_cons``, hard (no slack), on the posture that the stage's own step
  predicts: do-mpc evaluates nonlinear constraints at (x_k, u_k), k = 0..Np-1, so the
  distances of q(x_k, u_k) = q_{k+1} cover the predictions x_1..x_Np (constraints on x_k
  would bound the measured state and miss the last prediction).
* **Control horizon**: do-mpc has none. Ours holds V after Nc moves; here the same decision
  space comes from move blocking: equality rows u_k - u_{Nc-1} = 0 for k = Nc..Np-1, added
  to do-mpc's NLP between ``prepare_nlp`` and ``create_nlp`` (do-mpc's documented route to
  extra constraints).
* **Solver**: IPOPT as do-mpc sets it up (its options, exact Hessian, MUMPS), output off.
  Warm start (:attr:`DoMpcController.warm_start`): ``"shift"`` (default) moves do-mpc's
  previous solution one stage on before each solve (the last stage repeated), as ours
  shifts its warm start; ``"dompc"`` leaves do-mpc's own (the previous solution as it is).
  IPOPT's multipliers are reused as do-mpc reuses them. On the fast workflow do-mpc's own
  warm start led IPOPT to local infeasibility after 12 s and the run off the path
  (README, "do-mpc as an NMPC peer").

The applied input is do-mpc's u_0 (clipped to the voltage bounds, which IPOPT may pass by
its bound relaxation, ~1e-8 V). The step's cost, constraint check and predictions are this
project's evaluation (:class:`~nmpc.controller.cost.NmpcCost`) of do-mpc's inputs, equal to
do-mpc's objective at its solution (``tests/test_dompc.py``). ``solve_time_s`` is the wall
time of the do-mpc step (the parameters written and ``make_step``). A solve that raises or
returns non-finite inputs falls back as :class:`~nmpc.controller.nmpc.NMPC` does; one that
IPOPT reports as failed is applied, as do-mpc would, with IPOPT's status in ``solver_status``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from nmpc import NmpcError
from nmpc.controller.cost import CostEval
from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.geometry import Arm, Spheres
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import Reference
from nmpc.controller.solver import SolveResult
from nmpc.controller.transcription import CostTerms, ca_distances, ca_points, ca_step

if TYPE_CHECKING:
    from nmpc.controller.predictors import Predictor
    from nmpc.workflows.schema import ControllerConfig, Obstacle

__all__ = ["DoMpcController", "import_do_mpc"]


def import_do_mpc() -> tuple[Any, Any]:
    """``(casadi, do_mpc)``; an :class:`~nmpc.NmpcError` naming the extra when missing."""
    try:
        with warnings.catch_warnings():  # do-mpc warns that its optional OPC UA part is absent
            warnings.simplefilter("ignore")
            import casadi
            import do_mpc
    except ImportError:
        raise NmpcError(
            "controller dompc needs do-mpc and casadi: pip install 'nmpc-arm[dompc]'"
        ) from None
    return casadi, do_mpc


class DoMpcController(NMPC):
    """The NMPC's problem solved by do-mpc (module docstring); the same interface and
    :class:`~nmpc.controller.nmpc.StepResult` as :class:`~nmpc.controller.nmpc.NMPC`.

    ``predictor`` must be a :class:`~nmpc.controller.fastpred.FastPredictor` (the trained
    nets): its weights are written into the do-mpc model once, when the controller is built.
    """

    warm_start: str = "shift"
    """``"shift"``: do-mpc's previous solution moved one stage on before each solve;
    ``"dompc"``: do-mpc's own warm start (the previous solution unchanged)."""

    def __init__(
        self,
        cfg: ControllerConfig,
        path: Reference,
        obstacles: Spheres | Sequence[Obstacle],
        predictor: Predictor,
        Ts: float,
        arm: Arm | None = None,
    ):
        if not isinstance(predictor, FastPredictor):
            raise NmpcError("controller dompc needs the trained nets (a FastPredictor)")
        self._ca, self._do_mpc = import_do_mpc()
        super().__init__(cfg, path, obstacles, predictor, Ts, arm=arm)
        self._build(predictor.params)

    @property
    def predictor(self) -> Predictor:
        """The prediction model (the nets whose frozen weights do-mpc's model holds)."""
        return self._predictor

    @predictor.setter
    def predictor(self, p: Predictor) -> None:
        if getattr(self, "_predictor", None) is not None:
            raise NmpcError("controller dompc holds its nets' weights fixed (no online learning)")
        NMPC.predictor.fset(self, p)  # type: ignore[attr-defined]

    # -- the do-mpc problem ----------------------------------------------------
    def _build(self, params: NetParams) -> None:
        with warnings.catch_warnings():  # casadi's notice on numpy calls inside do-mpc
            warnings.simplefilter("ignore", FutureWarning)
            self._build_mpc(params)

    def _build_mpc(self, params: NetParams) -> None:
        ca, do_mpc = self._ca, self._do_mpc
        c, arm, obs = self.cfg, self.arm, self.obstacles
        self._posture = float(c.posture_weight) > 0.0
        model = do_mpc.model.Model("discrete", "SX")
        q = model.set_variable("_x", "q", (4, 1))
        dq = model.set_variable("_x", "dq", (4, 1))
        V = model.set_variable("_u", "V", (4, 1))
        for name, shape in (("ref", (3, 1)), ("w", (1, 1)), ("d_min", (1, 1))):
            model.set_variable("_tvp", name, shape)
        if self._posture:
            model.set_variable("_tvp", "q_plan", (4, 1))
            model.set_variable("_tvp", "w_q", (1, 1))
        q_next, dq_next = ca_step(ca, params, V, q, dq)
        model.set_rhs("q", q_next)
        model.set_rhs("dq", dq_next)
        model.setup()
        # the objective and constraints use the model's variables after setup
        q, dq, V = model.x["q"], model.x["dq"], model.u["V"]
        ref, w, d_min = model.tvp["ref"], model.tvp["w"], model.tvp["d_min"]
        q_next, _ = ca_step(ca, params, V, q, dq)

        terms = CostTerms.of(c)
        pts = ca_points(ca, q, arm)
        ds = ca_distances(ca, pts, arm, obs)
        psi = terms.psi(ca, pts[3] - ref, terms.softmin(ca, ds) if ds else None)
        if self._posture:
            psi = psi + model.tvp["w_q"] * ca.sumsqr(q - model.tvp["q_plan"])

        mpc = do_mpc.controller.MPC(model)
        s = mpc.settings
        s.n_horizon = self.Np
        s.t_step = self.Ts
        s.store_full_solution = False
        s.use_terminal_bounds = True  # the state bounds hold at x_Np too, as ours
        s.supress_ipopt_output()
        mpc.set_objective(mterm=psi, lterm=w * psi)
        mpc.set_rterm(V=0.0)  # eq. 10 has no input-rate term
        vmax = self.ub[:4]
        mpc.bounds["lower", "_u", "V"] = -vmax
        mpc.bounds["upper", "_u", "V"] = vmax
        dq_max = math.radians(float(c.dq_max_deg_s))
        mpc.bounds["lower", "_x", "dq"] = np.full(4, -dq_max)
        mpc.bounds["upper", "_x", "dq"] = np.full(4, dq_max)
        self._q_bounds = self.cost.joint_bounds
        if self._q_bounds is not None:
            mpc.bounds["lower", "_x", "q"] = self._q_bounds[0]
            mpc.bounds["upper", "_x", "q"] = self._q_bounds[1]
        if bool(c.hard_clearance) and len(obs) > 0:
            d_next = ca_distances(ca, ca_points(ca, q_next, arm), arm, obs)
            mpc.set_nl_cons("clearance", d_min - ca.vertcat(*d_next), ub=0.0)
        self._tvp = mpc.get_tvp_template()
        for k in range(self.Np + 1):
            self._tvp["_tvp", k, "w"] = 0.0 if k == 0 else 1.0
        self._d_min = math.nan
        mpc.set_tvp_fun(lambda _t: self._tvp)
        mpc.prepare_nlp()
        held = mpc.opt_x["_u", self.Nc - 1, 0]
        for k in range(self.Nc, self.Np):  # move blocking: the input is held after Nc moves
            mpc.nlp_cons.append(mpc.opt_x["_u", k, 0] - held)
            mpc.nlp_cons_lb.append(np.zeros(4))
            mpc.nlp_cons_ub.append(np.zeros(4))
        mpc.create_nlp()
        self.mpc = mpc
        """The do-mpc controller (``do_mpc.controller.MPC``)."""

    def reset(self, q: np.ndarray | None = None, dq: np.ndarray | None = None) -> None:
        super().reset(q, dq)
        self._guessed = False

    def set_parameters(self, ref: np.ndarray, q_ref: np.ndarray | None = None) -> None:
        """Write the step's time-varying parameters: ``ref`` (Np, 3) [m] the reference points
        at t + Ts .. t + Np Ts, ``q_ref`` (Np, 4) [rad] the planned postures (or None), and the
        bounds in force of :attr:`cost` (clearance, joint positions)."""
        tvp = self._tvp
        d_min = self.cost.clearance_bound
        new_d = d_min != self._d_min
        plan = self._posture and q_ref is not None
        for k in range(self.Np + 1):
            j = max(k - 1, 0)  # stage k holds the prediction of t + k Ts; stage 0's weight is 0
            tvp["_tvp", k, "ref"] = ref[j]
            if new_d:
                tvp["_tvp", k, "d_min"] = d_min
            if self._posture:
                tvp["_tvp", k, "w_q"] = float(self.cfg.posture_weight) if plan else 0.0
                if plan:
                    assert q_ref is not None
                    tvp["_tvp", k, "q_plan"] = q_ref[j]
        self._d_min = d_min
        jb = self.cost.joint_bounds
        if (
            jb is not None
            and self._q_bounds is not None
            and not (
                np.array_equal(jb[0], self._q_bounds[0])
                and np.array_equal(jb[1], self._q_bounds[1])
            )
        ):
            self.mpc.bounds["lower", "_x", "q"] = jb[0]  # do-mpc updates its NLP bounds
            self.mpc.bounds["upper", "_x", "q"] = jb[1]
            self._q_bounds = jb

    def _solve(
        self,
        evaluate: Callable[[np.ndarray, bool], CostEval],
        u0: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
        ref: np.ndarray,
        q_ref: np.ndarray | None,
    ) -> SolveResult:
        mpc = self.mpc
        self.set_parameters(ref, q_ref)
        x0 = np.concatenate([q, dq]).reshape(8, 1)
        if not self._guessed:  # do-mpc's initial guess: the measured state, zero inputs
            mpc.x0 = x0
            mpc.u0 = np.zeros((4, 1))
            mpc.set_initial_guess()
            self._guessed = True
        elif self.warm_start == "shift":
            x = mpc.opt_x_num
            for k in range(self.Np):  # stage k starts from the previous solution's stage k + 1
                x["_x", k, 0, -1] = x["_x", k + 1, 0, -1]
                x["_u", k, 0] = x["_u", min(k + 1, self.Np - 1), 0]
        mpc.make_step(x0)
        stats = mpc.solver_stats
        U = np.concatenate([np.asarray(mpc.opt_x_num["_u", k, 0]).ravel() for k in range(self.Nc)])
        u = np.clip(U, self.lb, self.ub)
        ev = evaluate(u, False)
        viol = float(np.max(-ev.g, initial=0.0))
        return SolveResult(
            u=u,
            f=float(ev.f),
            ev=ev,
            status=str(stats.get("return_status", "")),
            iterations=int(stats.get("iter_count", 0)),
            converged=bool(stats.get("success", False)),
            max_violation=max(viol, 0.0),
        )
