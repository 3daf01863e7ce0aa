"""The NMPC's optimal control problem solved by this project's SQP, CasADi and acados.

One problem, every solver: the dedicated SQP of :mod:`nmpc.controller.solver` (on
:class:`~nmpc.controller.cost.NmpcCost` and the float64
:class:`~nmpc.controller.fastpred.FastPredictor`), CasADi's ``nlpsol`` with ``sqpmethod`` +
qpOASES and with IPOPT on the same problem written symbolically (MLP rollout, forward
kinematics, capsule-sphere distances, cost eq. 10 with the smooth norm and soft minimum,
eq. 12-13 and the hard clearance), and, with ``--acados-python``, acados' SQP and SQP-RTI
(``benchmarks/nmpc_acados.py``, run in its own virtual environment).

* Weights: the first model under ``data/models/`` (or ``--model DIR``); without one,
  seeded random weights with the workflow's architecture and a physically scaled
  normalisation.
* States: ``--states`` postures on the paper path (inverse kinematics of the reference at
  evenly spaced times of one lap, with the reference velocity mapped to joint rates),
  visited in order; each solve is warm-started from this project's solution at the previous
  state shifted by one step, and every solver gets the same start.
* Stopping: one KKT test for every solver, in its own multipliers: stationarity
  ``‖∇L‖∞ <= --kkt-tol`` and infeasibility ``<= --feas-tol`` (ours: ``solve_sqp(kkt_tol=)``;
  sqpmethod: ``tol_du``/``tol_pr``; IPOPT: ``tol``, ``dual_inf_tol``, ``compl_inf_tol``,
  ``constr_viol_tol``; acados: ``tol_stat``/``tol_comp``/``tol_eq``/``tol_ineq``).
* Measured afterwards at every returned point, the same way for every solver
  (:func:`kkt`): stationarity, complementarity and feasibility from this project's
  evaluation; "KKT-converged" counts the points that meet the tolerances there.
* CasADi settings: sqpmethod ``max_iter_ls = 30``, ``beta = 0.5``, the exact Hessian with
  eigenvalue clipping (``--casadi-hessian``: also eigen-reflect, a generalised Gauss-Newton
  Hessian through ``hess_lag``, limited-memory); JIT (``jit = True``, gcc ``-O1``) unless
  ``--no-jit``.
* Timing: solvers are built once per configuration (excluded), one untimed warm-up solve
  each; every solve is timed with ``time.perf_counter`` around the call, ``--repeat`` times.
* Agreement: every solution is scored with the project's own cost and constraints; the
  transcription is checked against it at the same point.

Run: ``python benchmarks/nmpc_solver.py`` (needs the ``bench`` extra: casadi);
``--readme`` rewrites the table in ``benchmarks/README.md``; set-up of acados there.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nmpc import NmpcError
from nmpc.controller.cost import NmpcCost
from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.geometry import Arm, Spheres, end_effector_jac, inverse_kinematics
from nmpc.controller.path import PolylinePath
from nmpc.controller.solver import compiled_sqp, solve_sqp
from nmpc.controller.transcription import CostTerms, ca_distances, ca_points, ca_step
from nmpc.workflows.schema import Workflow, load_workflow

__all__ = ["casadi_nlp", "kkt", "load_params", "path_states", "random_params", "run"]

HERE = Path(__file__).resolve().parent
CONFIGS = [(Np, Nc) for Np in (5, 10, 20) for Nc in (1, 2, 5)]


# -- problem data -------------------------------------------------------------------
def random_params(wf: Workflow, seed: int = 0) -> NetParams:
    """Seeded random weights with ``wf.model``'s architecture; normalisation scaled to the
    plant (V ~ 6 V, q ~ 1 rad, dq ~ 1 rad/s; increments ~ 0.3 rad per step)."""
    rng = np.random.default_rng(seed)
    n_out = 2 if wf.model.predict_velocity else 1
    widths = (9, *wf.model.hidden, n_out)
    ws = tuple(
        rng.normal(0.0, 1.0 / math.sqrt(i), (4, o, i)) for i, o in itertools.pairwise(widths)
    )
    bs = tuple(rng.normal(0.0, 0.1, (4, o)) for o in widths[1:])
    x_std = np.tile([6.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], (4, 1))
    x_mean = np.tile([0.0, 0.0, 1.0, -1.4, -0.3, 0.0, 0.0, 0.0, 0.0], (4, 1))
    y_std = np.full((4, n_out), 0.3)
    return NetParams(
        ws,
        bs,
        x_mean,
        x_std,
        np.zeros((4, n_out)),
        y_std,
        wf.Ts,
        increment=wf.model.increment_target,
        predict_velocity=wf.model.predict_velocity,
    )


def load_params(wf: Workflow, model_dir: Path | None, seed: int) -> tuple[NetParams, str]:
    """Weights of ``model_dir`` (or the first ``data/models/*``), else :func:`random_params`."""
    if model_dir is None:
        cands = sorted(
            p for p in (HERE.parent / "data" / "models").glob("*") if (p / "model.json").is_file()
        )
        model_dir = cands[0] if cands else None
    if model_dir is None:
        return random_params(
            wf, seed
        ), f"random weights (seed {seed}, architecture {list(wf.model.hidden)})"
    from nmpc.controller.model import load_model

    model = load_model(model_dir)
    model.check_compatible(wf)
    return model.params(), f"trained model {model_dir}"


def path_states(
    wf: Workflow, n: int, arm: Arm, obstacles: Spheres
) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """``n`` (t [s], q [rad], dq [rad/s]) on the path over one lap, by IK with 5 cm clearance."""
    path = PolylinePath.from_config(wf.path)
    q = np.deg2rad([0.0, 60.0, -90.0, -30.0])
    out = []
    for t in np.arange(n) * wf.path.lap_time_s / n:
        q = inverse_kinematics(path.reference(t), q, arm, obstacles, 0.05, q_init=q)
        v = (path.reference(t + 1e-3) - path.reference(t - 1e-3)) / 2e-3
        _, J = end_effector_jac(q, arm)
        out.append((float(t), q.copy(), np.linalg.pinv(J) @ v))
    return out


# -- this project's solver ----------------------------------------------------------
@dataclass
class Ours:
    """The NMPC's evaluate closure (as in :meth:`nmpc.controller.nmpc.NMPC.step`) for one state:
    the compiled kernel when numba is there (``NMPC_NO_NUMBA=1``: the numpy path)."""

    pred: FastPredictor
    cost: NmpcCost
    Np: int
    Nc: int

    def __post_init__(self) -> None:
        self.hold = np.minimum(np.arange(self.Np), self.Nc - 1)

    def map_jac(self, J: np.ndarray) -> np.ndarray:
        Nc = self.Nc
        out = np.empty(J.shape[:2] + (Nc, 4))
        out[:, :, : Nc - 1] = J[:, :, : Nc - 1]
        out[:, :, Nc - 1] = J[:, :, Nc - 1 :].sum(axis=2)
        return out.reshape(J.shape[0], 4, 4 * Nc)

    def evaluator(self, q0: np.ndarray, dq0: np.ndarray, ref: np.ndarray):
        fused = self.cost.fused(self.pred, self.Nc)  # the compiled path the NMPC uses, if available
        if fused is not None:
            return lambda u, jac: fused(q0, dq0, ref, u, jac)[0]

        def evaluate(u: np.ndarray, jac: bool):
            V = u.reshape(self.Nc, 4)[self.hold]
            if jac:
                qp, dqp, dQ, dD = self.pred.rollout_jac(q0, dq0, V)
                return self.cost.evaluate(qp, dqp, ref, self.map_jac(dQ), self.map_jac(dD))
            qp, dqp = self.pred.rollout(q0, dq0, V)
            return self.cost.evaluate(qp, dqp, ref)

        return evaluate

    def solve(self, q0, dq0, ref, u0, lb, ub, max_iter: int, tol: float, kkt_tol: float | None):
        """This project's SQP as the NMPC runs it: compiled in one call
        (:func:`~nmpc.controller.solver.compiled_sqp`) where the kernels are available,
        else :func:`~nmpc.controller.solver.solve_sqp` on :meth:`evaluator`."""
        if not hasattr(self, "_compiled"):
            self._compiled = compiled_sqp(self.cost, self.pred, self.Nc)
        if self._compiled is not None:
            return self._compiled(
                q0, dq0, ref, u0, lb, ub, max_iter=max_iter, tol=tol, kkt_tol=kkt_tol
            )[0]
        evaluate = self.evaluator(q0, dq0, ref)
        return solve_sqp(evaluate, u0, lb, ub, max_iter=max_iter, tol=tol, kkt_tol=kkt_tol)


# -- symbolic transcription (nmpc.controller.transcription; shared with acados) --------


def casadi_nlp(p: NetParams, wf: Workflow, cfg, arm: Arm, obs: Spheres, Np: int, Nc: int):
    """The NLP ``{x, p, f, g}`` with ``p = [q0, dq0, ref (Np*3)]``, the bounds of ``g`` and the
    generalised Gauss-Newton Hessian of ``f`` (symmetric): ``Jrᵀ ∇²ψ Jr`` with the residual
    ``r_j = (ee_j - ref_j, D_O,j)`` and ``ψ`` the convex outer function of eq. 10.

    One step of the nets and one stage of cost and constraints are SX functions; the NLP (MX)
    calls them Np times, so the generated code (JIT) holds each function and its derivatives
    once (an all-SX NLP unrolls to megabytes of C that take minutes to compile)."""
    import casadi as ca

    terms = CostTerms.of(cfg)
    M = len(obs)
    hard = bool(cfg.hard_clearance) and M > 0
    V_s, q_s, dq_s, ref_s = (
        ca.SX.sym(n, k) for n, k in (("V", 4), ("q", 4), ("dq", 4), ("ref", 3))
    )
    step = ca.Function("step", [V_s, q_s, dq_s], list(ca_step(ca, p, V_s, q_s, dq_s)))
    pts = ca_points(ca, q_s, arm)
    e_s = pts[3] - ref_s
    ds_s = ca_distances(ca, pts, arm, obs)
    DO_s = terms.softmin(ca, ds_s) if ds_s else None
    stage = ca.Function(
        "stage",
        [q_s, ref_s],
        [
            terms.psi(ca, e_s, DO_s),
            ca.vertcat(*ds_s) if ds_s else ca.SX(0, 1),
            ca.vertcat(e_s, DO_s) if ds_s else e_s,
        ],
    )
    nr = 4 if M else 3
    rs = ca.SX.sym("r", nr)
    psi_r = terms.psi(ca, rs[:3], rs[3] if M else None)
    hpsi = ca.Function("hpsi", [rs], [ca.hessian(psi_r, rs)[0]])

    u = ca.MX.sym("u", 4 * Nc)
    par = ca.MX.sym("p", 8 + 3 * Np)
    q, dq = par[0:4], par[4:8]
    f = 0
    g_vel, g_clr, g_q, res = [], [], [], []
    for j in range(Np):
        V = u[4 * min(j, Nc - 1) : 4 * min(j, Nc - 1) + 4]
        q, dq = step(V, q, dq)
        fj, dsj, rj = stage(q, par[8 + 3 * j : 11 + 3 * j])
        f = f + fj
        res.append(rj)
        g_vel.append(dq)
        g_q.append(q)
        if hard:
            g_clr.append(dsj)
    n_clr = Np * 3 * M if hard else 0
    dq_max = math.radians(cfg.dq_max_deg_s)
    g = ca.vertcat(*g_vel, *g_clr)
    lbg = np.concatenate([np.full(4 * Np, -dq_max), np.full(n_clr, cfg.min_clearance)])
    ubg = np.concatenate([np.full(4 * Np, dq_max), np.full(n_clr, np.inf)])
    if getattr(cfg, "q_min_deg", None) is not None:  # joint-position bounds on the predictions
        g = ca.vertcat(g, *g_q)
        lbg = np.concatenate([lbg, np.tile(np.radians(cfg.q_min_deg), Np)])
        ubg = np.concatenate([ubg, np.tile(np.radians(cfg.q_max_deg), Np)])
    # generalised Gauss-Newton: the Hessian of the convex psi in r, mapped through dr/du
    r = ca.vertcat(*res)
    Jr = ca.jacobian(r, u)
    Hr = ca.diagcat(*[hpsi(rj) for rj in res])
    ggn = ca.mtimes([Jr.T, Hr, Jr])
    ggn = 0.5 * (ggn + ggn.T)
    return {"x": u, "p": par, "f": f, "g": g}, lbg, ubg, ggn


JIT = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O1"], "verbose": False}}


def casadi_solvers(
    nlp: dict,
    ggn,
    kkt_tol: float,
    feas_tol: float,
    max_iter: int,
    hessian: str,
    jit: bool = True,
) -> dict:
    """``{"sqpmethod": sqpmethod + qpOASES, "ipopt": IPOPT}`` for ``nlp`` (built once).

    ``hessian`` of sqpmethod: ``"exact-reflect"`` / ``"exact-clip"`` (the Lagrangian Hessian,
    eigenvalues reflected / clipped), ``"ggn"`` (the generalised Gauss-Newton Hessian of the
    cost through ``hess_lag``; constraint curvature left out), ``"limited-memory"`` (BFGS).
    Both stop on the KKT test: stationarity ``‖∇L‖∞ <= kkt_tol`` and infeasibility
    ``<= feas_tol``. IPOPT uses the exact Hessian."""
    import casadi as ca

    quiet = {"print_time": False, "error_on_fail": False, **(JIT if jit else {})}
    opts = {
        **quiet,
        "qpsol": "qpoases",
        "qpsol_options": {"printLevel": "none", "error_on_fail": False},
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "tol_pr": feas_tol,
        "tol_du": kkt_tol,
        "max_iter": max_iter,
        "max_iter_ls": 30,
        "beta": 0.5,
    }
    if hessian in ("exact-reflect", "exact-clip"):
        opts["hessian_approximation"] = "exact"
        opts["convexify_strategy"] = hessian.replace("exact-", "eigen-")
        opts["convexify_margin"] = 1e-7
    elif hessian == "ggn":
        x, p = nlp["x"], nlp["p"]
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", nlp["g"].numel())
        opts["hessian_approximation"] = "exact"
        opts["hess_lag"] = ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [lam_f * ggn])
    elif hessian == "limited-memory":
        opts["hessian_approximation"] = "limited-memory"
    else:
        raise ValueError(f"unknown sqpmethod Hessian {hessian!r}")
    sqp = ca.nlpsol("sqp", "sqpmethod", nlp, opts)
    ipopt = ca.nlpsol(
        "ipopt",
        "ipopt",
        nlp,
        {
            **quiet,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "tol": kkt_tol,
                "dual_inf_tol": kkt_tol,
                "compl_inf_tol": kkt_tol,
                "constr_viol_tol": feas_tol,
                "max_iter": max_iter,
                "hessian_approximation": "exact",
            },
        },
    )
    return {"sqpmethod": sqp, "ipopt": ipopt}


def casadi_hessian(choice: str, Nc: int) -> str:
    """The sqpmethod Hessian of ``--casadi-hessian`` for ``Nc`` (``auto``: exact with eigenvalue
    reflection at Nc = 1, generalised Gauss-Newton above)."""
    if choice != "auto":
        return choice
    return "exact-clip"


class _quiet_stdout:
    """Silence C-level writes to stdout (qpOASES prints a banner on its first solve)."""

    def __enter__(self) -> None:
        sys.stdout.flush()
        self._saved = os.dup(1)
        self._null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(self._null, 1)

    def __exit__(self, *exc: object) -> None:
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)
        os.close(self._null)


# -- one measure for every solver ---------------------------------------------------
NEAR = 1e-2  # constraints farther than this from active get no multiplier in the measure


def kkt(ev, u: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> tuple[float, float, float]:
    """``(stationarity, complementarity, feasibility)`` of ``u`` from the project's evaluation
    ``ev`` (with derivatives) at ``u``, the same for every solver (no solver's multipliers):

    * feasibility: the largest violation of ``g >= 0`` and of the bounds;
    * multipliers ``λ >= 0`` of the constraints ``c_i(u) >= 0`` (rows of ``g`` and the bounds)
      with ``c_i <= NEAR``: those that minimise ``max(‖∇f - Σ λ_i ∇c_i‖∞, max_i λ_i c_i⁺)``
      (a linear program), so a solver whose own multipliers meet a KKT test of tolerance
      ``tol`` in the ∞-norm meets it here too; an interior-point solution keeps its
      constraints a little off their bounds, and its multipliers count through the
      complementarity term;
    * stationarity ``‖∇f - Σ λ_i ∇c_i‖∞`` and complementarity ``max λ_i c_i⁺`` at them.
    """
    from scipy.optimize import linprog

    grad, _, Jg = ev.derivatives()
    g = ev.g
    feas = max(
        float(np.max(-g, initial=0.0)),
        float(np.max(lb - u, initial=0.0)),
        float(np.max(u - ub, initial=0.0)),
    )
    n = u.size
    eye = np.eye(n)
    c = np.concatenate([g, u - lb, ub - u])
    near = c <= NEAR
    A = np.vstack([Jg, eye, -eye])[near]  # constraint gradients (k, n)
    c = np.maximum(c[near], 0.0)
    k = A.shape[0]
    if k == 0:
        return float(np.max(np.abs(grad))), 0.0, feas
    # variables (λ, t): min t  s.t.  ±(grad - Aᵀλ) <= t,  c_i λ_i <= t,  λ >= 0
    ones = np.ones((n, 1))
    A_ub = np.vstack(
        [
            np.hstack([-A.T, -ones]),
            np.hstack([A.T, -ones]),
            np.hstack([np.diag(c), -np.ones((k, 1))]),
        ]
    )
    b_ub = np.concatenate([-grad, grad, np.zeros(k)])
    cost = np.zeros(k + 1)
    cost[-1] = 1.0
    lp = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=(0, None), method="highs")
    lam = lp.x[:k] if lp.status == 0 else np.zeros(k)
    return float(np.max(np.abs(grad - A.T @ lam))), float(np.max(lam * c)), feas


@dataclass
class Record:
    """What one solver did over the states of one configuration."""

    times: list = field(default_factory=list)
    per_iter: list = field(default_factory=list)
    iters: list = field(default_factory=list)
    stat: list = field(default_factory=list)
    comp: list = field(default_factory=list)
    feas: list = field(default_factory=list)
    native_ok: int = 0
    conv: int = 0
    lower: int = 0
    higher: int = 0
    rel: list = field(default_factory=list)
    n: int = 0
    errors: list = field(default_factory=list)

    def add(
        self,
        ev,
        u,
        lb,
        ub,
        times: list[float],
        iters: int,
        native_ok: bool,
        f_ours: float | None,
        kkt_tol: float,
        feas_tol: float,
    ) -> None:
        self.n += 1
        self.times += times
        self.iters.append(iters)
        self.per_iter.append(float(np.median(times)) / max(iters, 1))
        self.native_ok += int(native_ok)
        st, co, fe = kkt(ev, u, lb, ub)
        self.stat.append(st)
        self.comp.append(co)
        self.feas.append(fe)
        self.conv += int(st <= kkt_tol and co <= kkt_tol and fe <= feas_tol)
        if f_ours is not None and fe <= 1e-6:
            r = (ev.f - f_ours) / max(abs(f_ours), 1e-12)
            self.rel.append(abs(r))
            self.lower += int(r < -1e-6)
            self.higher += int(r > 1e-6)

    def row(self, Np: int, Nc: int, solver: str, ours_med: float | None, **extra) -> dict:
        med = _pct(self.times, 50) if self.times else float("nan")
        return {
            "Np": Np,
            "Nc": Nc,
            "solver": solver,
            "med": med,
            "p99": _pct(self.times, 99) if self.times else float("nan"),
            "ratio": (ours_med / med) if ours_med is not None and self.times else float("nan"),
            "per_iter": float(np.median(self.per_iter)) if self.per_iter else float("nan"),
            "iters_med": float(np.median(self.iters)) if self.iters else float("nan"),
            "iters_max": int(max(self.iters)) if self.iters else 0,
            "conv": self.conv,
            "native_ok": self.native_ok,
            "n": self.n,
            "stat_med": float(np.median(self.stat)) if self.stat else float("nan"),
            "stat_max": max(self.stat) if self.stat else float("nan"),
            "comp_max": max(self.comp) if self.comp else float("nan"),
            "feas_max": max(self.feas) if self.feas else float("nan"),
            "lower": self.lower,
            "higher": self.higher,
            "rel_max": max(self.rel) if self.rel else float("nan"),
            "errors": self.errors,
            **extra,
        }


def _pct(x: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(x), p))


def warm_start(u_prev: np.ndarray, Nc: int, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """The previous solution shifted by one step (the last input repeated), clipped."""
    U = u_prev.reshape(Nc, 4)
    return np.clip(np.concatenate([U[1:], U[-1:]]).ravel(), lb, ub)


def solve_ours(ours: Ours, state, u0, lb, ub, repeat, max_iter, tol, kkt_tol):
    """``(result, times)`` of ``repeat`` timed solves of this project's SQP at ``state``
    ``(q0, dq0, ref)``."""
    times, res = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = ours.solve(*state, u0, lb, ub, max_iter, tol, kkt_tol)
        times.append(time.perf_counter() - t0)
    return res, times


def warm_up_ours(ours: Ours, wf: Workflow, path: PolylinePath, state, Np, Nc, lb, ub) -> None:
    """One untimed solve (loads the compiled kernels for this shape)."""
    t, q0, dq0 = state
    ref = path.reference(t + wf.Ts * np.arange(1, Np + 1))
    ours.solve(q0, dq0, ref, np.zeros(4 * Nc), lb, ub, 5, 1e-8, None)


# -- the run ------------------------------------------------------------------------
def run(
    wf: Workflow,
    params: NetParams,
    states,
    repeat: int,
    tol: float,
    kkt_tol: float,
    feas_tol: float,
    max_iter: int,
    configs=CONFIGS,
    hessian: str = "auto",
    ours_stop: str = "kkt",
    jit: bool = True,
    log=print,
) -> list[dict]:
    """Solve every state for every (Np, Nc) with ours, sqpmethod and IPOPT; one row per
    configuration and solver."""
    import casadi as ca

    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    obs = Spheres.from_config(wf.obstacles)
    path = PolylinePath.from_config(wf.path)
    pred = FastPredictor(params)
    rows = []
    for Np, Nc in configs:
        cfg = wf.controller.model_copy(update={"Np": Np, "Nc": Nc})
        cost = NmpcCost(cfg, arm, obs)
        ours = Ours(pred, cost, Np, Nc)
        nlp, lbg, ubg, ggn = casadi_nlp(params, wf, cfg, arm, obs, Np, Nc)
        hess = casadi_hessian(hessian, Nc)
        t_build = time.perf_counter()
        with _quiet_stdout():
            solvers = casadi_solvers(nlp, ggn, kkt_tol, feas_tol, max_iter, hess, jit)
        t_build = time.perf_counter() - t_build
        f_cas = ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])
        lb, ub = np.full(4 * Nc, -cfg.V_max), np.full(4 * Nc, cfg.V_max)
        t_w, q_w, dq_w = states[0]  # one untimed warm-up solve each
        p_w = np.concatenate(
            [q_w, dq_w, path.reference(t_w + wf.Ts * np.arange(1, Np + 1)).ravel()]
        )
        with _quiet_stdout():
            for S in solvers.values():
                S(x0=np.zeros(4 * Nc), p=p_w, lbx=lb, ubx=ub, lbg=lbg, ubg=ubg)
        warm_up_ours(ours, wf, path, states[0], Np, Nc, lb, ub)
        rec = {k: Record() for k in ("ours", *solvers)}
        transcription = 0.0
        u_prev = np.zeros(4 * Nc)
        k_tol = kkt_tol if ours_stop == "kkt" else None
        for t, q0, dq0 in states:
            ref = path.reference(t + wf.Ts * np.arange(1, Np + 1))
            evaluate = ours.evaluator(q0, dq0, ref)
            u0 = warm_start(u_prev, Nc, lb, ub)
            pvec = np.concatenate([q0, dq0, ref.ravel()])
            try:
                res, times = solve_ours(
                    ours, (q0, dq0, ref), u0, lb, ub, repeat, max_iter, tol, k_tol
                )
            except Exception as err:
                rec["ours"].errors.append(f"Np={Np} Nc={Nc} t={t:.2f}: {type(err).__name__}: {err}")
                continue
            u_prev = res.u
            rec["ours"].add(
                evaluate(res.u, True), res.u, lb, ub, times, res.iterations, res.converged,
                None, kkt_tol, feas_tol,
            )  # fmt: skip
            transcription = max(
                transcription, abs(float(f_cas(res.u, pvec)) - res.f) / max(abs(res.f), 1e-12)
            )
            with _quiet_stdout():  # outside the timed calls
                for name, S in solvers.items():
                    times = []
                    for _ in range(repeat):
                        t0 = time.perf_counter()
                        sol = S(x0=u0, p=pvec, lbx=lb, ubx=ub, lbg=lbg, ubg=ubg)
                        times.append(time.perf_counter() - t0)
                    try:
                        st = S.stats()
                    except RuntimeError as err:  # seen once from sqpmethod at (20, 5)
                        st = {"iter_count": max_iter, "success": False}
                        rec[name].errors.append(f"Np={Np} Nc={Nc} t={t:.2f}: stats(): {err}")
                    u = np.asarray(sol["x"]).ravel()
                    rec[name].add(
                        evaluate(u, True), u, lb, ub, times, int(st["iter_count"]),
                        bool(st["success"]), res.f, kkt_tol, feas_tol,
                    )  # fmt: skip
        ours_med = _pct(rec["ours"].times, 50) if rec["ours"].times else None
        labels = {
            "ours": f"ours (SQP, {cfg.sqp_hessian} Hessian, stop: {ours_stop})",
            "sqpmethod": f"CasADi sqpmethod+qpOASES, {hess}",
            "ipopt": "CasADi IPOPT (exact Hessian)",
        }
        for k, r in rec.items():
            rows.append(
                r.row(Np, Nc, labels[k], ours_med, build_s=t_build, transcription=transcription)
            )
        log(
            f"Np={Np:2d} Nc={Nc}: "
            + ", ".join(f"{k} {_pct(r.times, 50) * 1e3:.2f} ms" for k, r in rec.items() if r.times)
            + f" (CasADi build {t_build:.1f} s)"
        )
    return rows


def table(rows: list[dict]) -> str:
    """The markdown table of :func:`run`'s (and the acados run's) rows."""
    ms = 1e3
    lines = [
        "| Np | Nc | solver | median / p99 [ms] | ours / this | per iteration [ms] "
        "| iterations median (max) | KKT-converged (own status) | stationarity median / max "
        "| complementarity max | feasibility max | cost vs ours: lower / higher (>1e-6 rel.) |",
        "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        ratio = "—" if r["solver"].startswith("ours") else f"{r['ratio']:.2f}"
        vs = "—" if r["solver"].startswith("ours") else f"{r['lower']} / {r['higher']}"
        lines.append(
            f"| {r['Np']} | {r['Nc']} | {r['solver']} | {r['med'] * ms:.3f} / {r['p99'] * ms:.3f} "
            f"| {ratio} | {r['per_iter'] * ms:.3f} | {r['iters_med']:g} ({r['iters_max']}) "
            f"| {r['conv']}/{r['n']} ({r['native_ok']}) | {r['stat_med']:.1e} / {r['stat_max']:.1e} "
            f"| {r['comp_max']:.1e} | {r['feas_max']:.1e} | {vs} |"
        )
    return "\n".join(lines)


def run_acados(python: str, argv: list[str], log=print) -> tuple[list[dict], str]:
    """The acados rows from ``benchmarks/nmpc_acados.py`` run by ``python`` (its own virtual
    environment: acados vendors its own CasADi), with the same problem arguments; its rows carry
    this project's solver timed in that process (``ours / this`` is from the same process)."""
    import json
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rows.json"
        cmd = [python, str(HERE / "nmpc_acados.py"), *argv, "--json", str(out)]
        log("acados: " + " ".join(cmd))
        subprocess.run(cmd, check=True, stdout=sys.stderr)
        data = json.loads(out.read_text(encoding="utf-8"))
    return data["rows"], data["head"]


def add_args(ap: argparse.ArgumentParser) -> None:
    """The problem arguments shared with ``benchmarks/nmpc_acados.py``."""
    ap.add_argument("--workflow", default="paper", help="workflow file or built-in name")
    ap.add_argument(
        "--model", type=Path, default=None, help="model directory (default: first data/models/*)"
    )
    ap.add_argument(
        "--states", type=int, default=40, help="states along the path per configuration"
    )
    ap.add_argument("--repeat", type=int, default=3, help="timed solves per state and solver")
    ap.add_argument(
        "--tol",
        type=float,
        default=None,
        help="our native tolerance (--ours-stop native; default: the workflow's)",
    )
    ap.add_argument(
        "--kkt-tol", type=float, default=1e-6, help="stationarity ‖∇L‖∞ of the stopping test"
    )
    ap.add_argument(
        "--feas-tol", type=float, default=1e-8, help="infeasibility of the stopping test"
    )
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument(
        "--configs",
        default=None,
        help="Np:Nc pairs, comma-separated (default: Np in {5, 10, 20} x Nc in {1, 2, 5})",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    ap.add_argument(
        "--ours-hessian",
        choices=("gauss_newton", "exact"),
        default=None,
        help="the QP Hessian of this project's SQP ([controller] sqp_hessian; default: the "
        "workflow's)",
    )
    ap.add_argument(
        "--ours-stop",
        choices=("kkt", "native"),
        default="kkt",
        help="this project's SQP stops on the KKT test (default) or its own test (tol)",
    )


def parse_configs(text: str | None) -> list[tuple[int, int]]:
    if not text:
        return list(CONFIGS)
    return [(int(a), int(b)) for a, b in (c.split(":") for c in text.split(","))]


def problem(a: argparse.Namespace):
    """``(wf, params, source, states, tol, configs)`` of the parsed arguments."""
    wf = load_workflow(a.workflow)
    if a.ours_hessian is not None:
        ctrl = wf.controller.model_copy(update={"sqp_hessian": a.ours_hessian})
        wf = wf.model_copy(update={"controller": ctrl})
    params, source = load_params(wf, a.model, a.seed)
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    obs = Spheres.from_config(wf.obstacles)
    states = path_states(wf, a.states, arm, obs)
    tol = a.tol if a.tol is not None else wf.controller.tol
    return wf, params, source, states, tol, parse_configs(a.configs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_args(ap)
    ap.add_argument(
        "--casadi-hessian",
        choices=("auto", "exact-reflect", "exact-clip", "ggn", "limited-memory"),
        default="auto",
        help="Hessian of CasADi's sqpmethod (auto: exact-clip)",
    )
    ap.add_argument("--no-jit", action="store_true", help="CasADi without JIT compilation")
    ap.add_argument(
        "--acados-python",
        default=None,
        help="python of a virtual environment with comma-deps-acados: add the acados rows",
    )
    ap.add_argument(
        "--acados-args", default="", help="extra arguments of nmpc_acados.py (one string)"
    )
    ap.add_argument("--no-casadi", action="store_true", help="acados rows only")
    ap.add_argument(
        "--readme", action="store_true", help="write the table into benchmarks/README.md"
    )
    a = ap.parse_args(argv)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # small matrices: a multithreaded BLAS only loses (README)
    try:
        import casadi
    except ImportError:
        print("casadi is not installed: pip install 'nmpc-arm[bench]'", file=sys.stderr)
        return 2
    try:
        wf, params, source, states, tol, configs = problem(a)
        rows: list[dict] = []
        if not a.no_casadi:
            rows = run(
                wf, params, states, a.repeat, tol, a.kkt_tol, a.feas_tol, a.max_iter, configs,
                a.casadi_hessian, a.ours_stop, not a.no_jit,
            )  # fmt: skip
    except NmpcError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    acados_head = ""
    if a.acados_python:
        shared = [
            "--workflow", a.workflow, "--states", str(a.states), "--repeat", str(a.repeat),
            "--kkt-tol", repr(a.kkt_tol), "--feas-tol", repr(a.feas_tol),
            "--max-iter", str(a.max_iter), "--seed", str(a.seed), "--ours-stop", a.ours_stop,
            "--ours-hessian", wf.controller.sqp_hessian,
            "--configs", ",".join(f"{n}:{c}" for n, c in configs),
        ]  # fmt: skip
        if a.model is not None:
            shared += ["--model", str(a.model)]
        if a.tol is not None:
            shared += ["--tol", repr(a.tol)]
        try:
            ac_rows, acados_head = run_acados(a.acados_python, shared + a.acados_args.split())
        except Exception as err:  # the CasADi rows are still worth printing
            print(f"acados run failed: {err}", file=sys.stderr)
            ac_rows, acados_head = [], "acados run failed."
        order = {c: i for i, c in enumerate(configs)}
        rows = sorted(rows + ac_rows, key=lambda r: order[(r["Np"], r["Nc"])])
    trans = max((r.get("transcription", 0.0) for r in rows), default=0.0)
    head = (
        f"Workflow `{wf.name}` (Ts = {wf.Ts} s, {len(wf.obstacles)} obstacles, hard clearance "
        f"{wf.controller.hard_clearance}), {source}; {len(states)} states along the path x "
        f"{a.repeat} timed solves each. Stopping test of every solver: stationarity "
        f"‖∇L‖∞ <= {a.kkt_tol:g} and infeasibility <= {a.feas_tol:g} (in its own multipliers; ours "
        f"{'the same test' if a.ours_stop == 'kkt' else f'its native test, tol {tol:g}'}), max "
        f'{a.max_iter} iterations; "KKT-converged", stationarity and feasibility are measured '
        f"afterwards at each returned point, the same way for every solver (this project's "
        f"evaluation; the multipliers of the constraints within {NEAR:g} of active that minimise "
        f"the larger of stationarity ‖∇L‖∞ and complementarity max λ·c, a linear program; converged: "
        f"stationarity and complementarity <= {a.kkt_tol:g}, feasibility <= {a.feas_tol:g}). "
        f"CasADi: {'JIT (shell compiler, gcc -O1)' if not a.no_jit else 'no JIT'}, sqpmethod "
        f"max_iter_ls = 30, beta = 0.5, Hessian {a.casadi_hessian}. "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared), "
        f"Python {platform.python_version()}, numpy {np.__version__}, casadi {casadi.__version__}."
        + (f" {acados_head}" if acados_head else "")
        + f" Max relative difference between the transcriptions' costs and ours at the same "
        f"point: {trans:.1e}."
    )
    errs = [e for r in rows for e in r["errors"]]
    text = head + "\n\n" + table(rows)
    if errs:
        text += "\n\nExceptions raised (counted as not converged):\n\n" + "\n".join(
            f"* {e}" for e in errs
        )
    print()
    print(text)
    if a.readme:
        readme = HERE / "README.md"
        doc = readme.read_text(encoding="utf-8") if readme.is_file() else ""
        start, end = "<!-- nmpc_solver:begin -->", "<!-- nmpc_solver:end -->"
        if start in doc and end in doc:
            doc = doc[: doc.index(start) + len(start)] + "\n" + text + "\n" + doc[doc.index(end) :]
            readme.write_text(doc, encoding="utf-8")
        else:
            print("benchmarks/README.md has no table markers; not written", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
