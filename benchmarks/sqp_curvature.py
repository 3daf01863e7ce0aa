"""Which curvature the dedicated SQP's Hessian model misses: iterations to the KKT test.

The states, warm starts and stopping test of ``benchmarks/nmpc_solver.py`` (same
arguments), solved by :func:`nmpc.controller.solver.solve_sqp` on the numpy evaluation with
the QP's Hessian taken per iteration from one of these models (``--models``):

* ``gn_sr1``: the solver's own, the Gauss-Newton Hessian plus the structured SR1 correction;
* ``gn``: the Gauss-Newton Hessian alone;
* ``gn_fk``: the Gauss-Newton Hessian plus the exact curvature of the forward kinematics
  (the second derivatives of the end-effector position in q, by central differences,
  contracted with the tracking term's gradient in the end-effector position);
* ``cost``: the exact Hessian of the cost (central differences of its gradient);
* ``exact``: the exact Hessian of the Lagrangian, the cost's minus the constraints'
  curvature weighted by the last QP's multipliers (central differences);
* ``gn_net``: the Gauss-Newton Hessian plus the nets' rollout curvature (the adjoint pass
  of :meth:`FastPredictor.rollout_curvature`), the outer curvature still Gauss-Newton's;
* ``analytic``: ``[controller] sqp_hessian = "exact"``, the cost's exact Hessian as the
  controller computes it (:meth:`NmpcCost.exact_hessian`: the outer curvature through the
  rollout plus the rollout's own), and solved as it does (``secant = False``: negative
  eigenvalues reflected before the floor; the other models are floored only).

The difference models cost 2·4 Nc extra gradient evaluations per iteration: this counts
iterations, it does not time them. Prints one line per state and the median (max) of
each model's iterations.

Run: ``python benchmarks/sqp_curvature.py --model DIR --states 8 --configs 5:5``.
"""

from __future__ import annotations

import argparse
import os
import sys
from functools import partial
from pathlib import Path

os.environ["NMPC_NO_NUMBA"] = "1"  # the numpy evaluation, whose pieces are at hand here

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import nmpc_solver as bench

from nmpc.controller.cost import NmpcCost, hold_matrix
from nmpc.controller.fastpred import FastPredictor
from nmpc.controller.geometry import Arm, Spheres, end_effector_jac
from nmpc.controller.path import PolylinePath
from nmpc.controller.solver import solve_sqp

MODELS = ("gn_sr1", "gn", "gn_fk", "cost", "exact", "gn_net", "analytic")


def fd_hessian(evaluate, u: np.ndarray, lam: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Central differences of the Lagrangian's gradient ``grad f - J_g^T lam``, symmetrised."""
    n = u.size
    H = np.empty((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        g = []
        for up in (u + e, u - e):
            grad, _, J = evaluate(up, True).derivatives()
            g.append(grad - J.T @ lam)
        H[:, i] = (g[0] - g[1]) / (2.0 * h)
    return 0.5 * (H + H.T)


def fk_curvature(ours, pred, arm, cost, delta, q0, dq0, ref, u, h: float = 1e-6) -> np.ndarray:
    """``Σ_j Q_jᵀ M_j Q_j``, ``M_j = Σ_c (∂f/∂ee_c) ∇²_q ee_c(q_j)``, ``Q_j = dq_j/du``."""
    V = u.reshape(ours.Nc, 4)[ours.hold]
    qp, _, dQ, _ = pred.rollout_jac(q0, dq0, V)
    Qu = ours.map_jac(dQ)
    ee, _ = end_effector_jac(qp, arm)
    e = ee - ref
    D = np.sqrt((e * e).sum(axis=1) + delta**2)
    g_ee = (cost._cP * np.exp(D) / D)[:, None] * e
    H = np.zeros((u.size, u.size))
    for j in range(qp.shape[0]):
        M = np.empty((4, 4))
        for b in range(4):
            d = np.zeros(4)
            d[b] = h
            dJ = (end_effector_jac(qp[j] + d, arm)[1] - end_effector_jac(qp[j] - d, arm)[1]) / (
                2 * h
            )
            M[:, b] = g_ee[j] @ dJ
        H += Qu[j].T @ (0.5 * (M + M.T)) @ Qu[j]
    return H


def rollout_terms(ours, pred, cost, q0, dq0, ref, u):
    """``(nets, analytic)`` at ``u``: the nets' rollout curvature in ``u`` and the cost's
    exact Hessian (:meth:`NmpcCost.exact_hessian`)."""
    V = u.reshape(ours.Nc, 4)[ours.hold]
    qp, _, dQ, _ = pred.rollout_jac(q0, dq0, V)
    Qu = ours.map_jac(dQ)
    g_q, _ = cost.outer_derivatives(qp, ref)
    Mh = hold_matrix(ours.hold, u.size)
    nets = Mh.T @ pred.rollout_curvature(q0, dq0, V, g_q) @ Mh
    return nets, cost.exact_hessian(pred, q0, dq0, V, qp, Qu, ref, ours.hold)


def hook(model: str, evaluate, fk, terms):
    """The ``hessian`` argument of :func:`solve_sqp` for one model (None: the solver's own)."""
    if model == "gn":
        return lambda u, H, lam: H
    if model == "gn_fk":
        return lambda u, H, lam: H + fk(u)
    if model == "cost":
        return lambda u, H, lam: fd_hessian(evaluate, u, 0.0 * lam)
    if model == "exact":
        return lambda u, H, lam: fd_hessian(evaluate, u, lam)
    if model == "gn_net":
        return lambda u, H, lam: H + terms(u)[0]
    if model == "analytic":
        return lambda u, H, lam: terms(u)[1]
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    bench.add_args(ap)
    ap.add_argument(
        "--models", default=",".join(MODELS), help="comma-separated, of " + ", ".join(MODELS)
    )
    a = ap.parse_args(argv)
    models = a.models.split(",")
    if not set(models) <= set(MODELS):
        ap.error(f"--models: one of {', '.join(MODELS)}")
    wf, params, source, states, tol, configs = bench.problem(a)
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    obs = Spheres.from_config(wf.obstacles)
    path = PolylinePath.from_config(wf.path)
    pred = FastPredictor(params)
    print(f"model: {source}; KKT tolerance {a.kkt_tol:g}, max {a.max_iter} iterations")
    for Np, Nc in configs:
        cfg = wf.controller.model_copy(update={"Np": Np, "Nc": Nc})
        cost = NmpcCost(cfg, arm, obs)
        ours = bench.Ours(pred, cost, Np, Nc)
        lb, ub = np.full(4 * Nc, -cfg.V_max), np.full(4 * Nc, cfg.V_max)
        u_prev = np.zeros(4 * Nc)
        its: dict[str, list[int]] = {m: [] for m in models}
        for t, q0, dq0 in states:
            ref = path.reference(t + wf.Ts * np.arange(1, Np + 1))
            evaluate = ours.evaluator(q0, dq0, ref)
            fk = partial(fk_curvature, ours, pred, arm, cost, cfg.smooth_delta, q0, dq0, ref)
            terms = partial(rollout_terms, ours, pred, cost, q0, dq0, ref)
            hooks = {m: hook(m, evaluate, fk, terms) for m in models}
            u0 = bench.warm_start(u_prev, Nc, lb, ub)
            line = []
            for m in models:
                r = solve_sqp(
                    evaluate,
                    u0,
                    lb,
                    ub,
                    max_iter=a.max_iter,
                    tol=tol,
                    kkt_tol=a.kkt_tol,
                    hessian=hooks[m],
                    secant=m != "analytic",
                )
                if m == models[0]:
                    u_prev = r.u
                its[m].append(r.iterations)
                line.append(f"{m} {r.iterations:3d} {r.status:<10} f {r.f:.6g}")
            print(f"Np={Np} Nc={Nc} t={t:6.2f} | " + " | ".join(line), flush=True)
        print(
            f"Np={Np} Nc={Nc} iterations median (max): "
            + ", ".join(f"{m} {np.median(v):g} ({max(v)})" for m, v in its.items())
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
