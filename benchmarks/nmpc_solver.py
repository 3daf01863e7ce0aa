"""The NMPC's optimal control problem solved by this project's SQP and by CasADi.

One problem, three solvers: the dedicated SQP of :mod:`nmpc.controller.solver`
(on :class:`~nmpc.controller.cost.NmpcCost` and the float64
:class:`~nmpc.controller.fastpred.FastPredictor`), and CasADi's ``nlpsol`` with
``sqpmethod`` + qpOASES and with IPOPT on the same problem written symbolically
(MLP rollout, forward kinematics, capsule-sphere distances, cost eq. 10 with the
smooth norm and soft minimum, eq. 12-13 and the hard clearance).

* Weights: the first model under ``data/models/`` (or ``--model DIR``); without one,
  seeded random weights with the workflow's architecture and a physically scaled
  normalisation.
* States: ``--states`` postures on the paper path (inverse kinematics of the
  reference at evenly spaced times of one lap, with the reference velocity mapped to
  joint rates), visited in order; each solve is warm-started from this project's
  solution at the previous state shifted by one step, and all three solvers get the
  same start.
* Timing: CasADi's functions are built once per configuration (excluded); every
  solve is timed with ``time.perf_counter`` around the call, ``--repeat`` times.
* Agreement: every solution is scored with the project's own cost (and its
  constraints), so the costs compare like with like; the CasADi transcription is
  checked against it at the same point.

Run: ``python benchmarks/nmpc_solver.py`` (needs the ``bench`` extra: casadi);
``--readme`` rewrites the table in ``benchmarks/README.md``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nmpc import NmpcError
from nmpc.controller.cost import NmpcCost
from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.geometry import Arm, Spheres, end_effector_jac, inverse_kinematics
from nmpc.controller.path import PolylinePath
from nmpc.controller.solver import solve_sqp
from nmpc.workflows.schema import Workflow, load_workflow

__all__ = ["casadi_nlp", "load_params", "path_states", "random_params", "run"]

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


# -- CasADi transcription -----------------------------------------------------------
def casadi_nlp(p: NetParams, wf: Workflow, cfg, arm: Arm, obs: Spheres, Np: int, Nc: int):
    """The NLP ``{x, p, f, g}`` (SX) with ``p = [q0, dq0, ref (Np*3)]`` and the bounds of ``g``."""
    import casadi as ca

    u = ca.SX.sym("u", 4 * Nc)
    par = ca.SX.sym("p", 8 + 3 * Np)
    q, dq = par[0:4], par[4:8]
    L = arm.lengths
    kappa = float(getattr(cfg, "softmin_sharpness", 200.0))
    cP = cfg.Q / (math.exp(cfg.DP_max) - math.exp(cfg.DP_min))
    cR = cfg.R / (math.exp(-cfg.DO_min) - math.exp(-cfg.DO_max))
    f = 0
    g_vel, g_clr, g_q = [], [], []
    hard = bool(cfg.hard_clearance) and len(obs) > 0
    for j in range(Np):
        V = u[4 * min(j, Nc - 1) : 4 * min(j, Nc - 1) + 4]
        qn, dqn = [], []
        for i in range(4):
            x = (ca.vertcat(V[i], q, dq) - p.x_mean[i]) / p.x_std[i]
            a = x
            for li, (w, b) in enumerate(zip(p.weights, p.biases, strict=True)):
                a = ca.mtimes(ca.DM(w[i]), a) + ca.DM(b[i])
                if li < len(p.weights) - 1:
                    a = ca.tanh(a)
            y = a * ca.DM(p.y_std[i]) + ca.DM(p.y_mean[i])
            qi = q[i] + y[0] if p.increment else y[0]
            qn.append(qi)
            if p.predict_velocity:
                dqn.append(dq[i] + y[1] if p.increment else y[1])
        qn = ca.vertcat(*qn)
        dqn = ca.vertcat(*dqn) if p.predict_velocity else (qn - q) / p.Ts
        q, dq = qn, dqn
        # forward kinematics: shoulder, elbow, wrist, tip
        phi = [q[1], q[1] + q[2], q[1] + q[2] + q[3]]
        rho, z = 0, 0
        pts = [ca.DM.zeros(3)]
        for k in range(3):
            rho = rho + L[k] * ca.cos(phi[k])
            z = z + L[k] * ca.sin(phi[k])
            pts.append(ca.vertcat(ca.cos(q[0]) * rho, ca.sin(q[0]) * rho, z))
        e = pts[3] - par[8 + 3 * j : 11 + 3 * j]
        DP = ca.sqrt(ca.sumsqr(e) + cfg.smooth_delta**2)
        f = f + cP * (ca.exp(DP) - math.exp(cfg.DP_min))
        ds = []
        for s in range(3):
            a_, ab = pts[s], pts[s + 1] - pts[s]
            for m in range(len(obs)):
                c = ca.DM(obs.centers[m])
                t = ca.fmin(ca.fmax(ca.dot(c - a_, ab) / ca.dot(ab, ab), 0.0), 1.0)
                ds.append(ca.norm_2(c - (a_ + t * ab)) - obs.radii[m] - arm.link_radius)
        if ds:
            DO = -ca.log(sum(ca.exp(-kappa * d) for d in ds)) / kappa
            f = f + cR * (ca.exp(-DO) - math.exp(-cfg.DO_max))
        else:
            f = f - cR * math.exp(-cfg.DO_max)
        g_vel.append(dq)
        g_q.append(q)
        if hard:
            g_clr += ds
    dq_max = math.radians(cfg.dq_max_deg_s)
    g = ca.vertcat(*g_vel, *g_clr)
    lbg = np.concatenate([np.full(4 * Np, -dq_max), np.full(len(g_clr), cfg.min_clearance)])
    ubg = np.concatenate([np.full(4 * Np, dq_max), np.full(len(g_clr), np.inf)])
    if getattr(cfg, "q_min_deg", None) is not None:  # joint-position bounds on the predictions
        g = ca.vertcat(g, *g_q)
        lbg = np.concatenate([lbg, np.tile(np.radians(cfg.q_min_deg), Np)])
        ubg = np.concatenate([ubg, np.tile(np.radians(cfg.q_max_deg), Np)])
    return {"x": u, "p": par, "f": f, "g": g}, lbg, ubg


def casadi_solvers(nlp: dict, tol: float, max_iter: int, hessian: str = "limited-memory") -> dict:
    """``{"sqp": sqpmethod + qpOASES, "ipopt": IPOPT}`` for ``nlp`` (built once).

    ``hessian`` of sqpmethod: ``"limited-memory"`` (BFGS; converged on every state in our
    trials) or ``"exact"`` (Lagrangian Hessian, convexified by regularisation; often stops at
    max_iter on this problem). IPOPT always uses the exact Hessian."""
    hess = {"hessian_approximation": hessian}
    if hessian == "exact":
        hess["convexify_strategy"] = "regularize"
    import casadi as ca

    quiet = {"print_time": False, "error_on_fail": False}
    sqp = ca.nlpsol(
        "sqp",
        "sqpmethod",
        nlp,
        {
            **quiet,
            "qpsol": "qpoases",
            "qpsol_options": {"printLevel": "none", "error_on_fail": False},
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            **hess,
            "tol_pr": tol,
            "tol_du": tol,
            "max_iter": max_iter,
        },
    )
    ipopt = ca.nlpsol(
        "ipopt",
        "ipopt",
        nlp,
        {
            **quiet,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "tol": tol,
                "max_iter": max_iter,
                "hessian_approximation": "exact",
            },
        },
    )
    return {"sqp": sqp, "ipopt": ipopt}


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


# -- the run ------------------------------------------------------------------------
def _pct(x: list[float], p: float) -> float:
    return float(np.percentile(np.asarray(x), p))


def run(
    wf: Workflow,
    params: NetParams,
    states,
    repeat: int,
    tol: float,
    max_iter: int,
    configs=CONFIGS,
    hessian: str = "limited-memory",
    log=print,
) -> list[dict]:
    """Solve every state for every (Np, Nc) with the three solvers; one row per configuration."""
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
        nlp, lbg, ubg = casadi_nlp(params, wf, cfg, arm, obs, Np, Nc)
        t_build = time.perf_counter()
        solvers = casadi_solvers(nlp, tol, max_iter, hessian)
        f_cas = ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])
        t_build = time.perf_counter() - t_build
        lb, ub = np.full(4 * Nc, -cfg.V_max), np.full(4 * Nc, cfg.V_max)
        t_w, q_w, dq_w = states[0]  # one untimed warm-up solve each
        p_w = np.concatenate(
            [q_w, dq_w, path.reference(t_w + wf.Ts * np.arange(1, Np + 1)).ravel()]
        )
        with _quiet_stdout():
            for S in solvers.values():
                S(x0=np.zeros(4 * Nc), p=p_w, lbx=lb, ubx=ub, lbg=lbg, ubg=ubg)
        times = {"ours": [], "sqp": [], "ipopt": []}
        rel = {"sqp": [], "ipopt": []}
        worse = {"sqp": 0, "ipopt": 0}  # ours found a higher cost than CasADi by more than 1e-6
        fails = {"ours": 0, "sqp": 0, "ipopt": 0}
        transcription = 0.0
        errors: list[str] = []
        u_prev = np.zeros(4 * Nc)
        for t, q0, dq0 in states:
            ref = path.reference(t + wf.Ts * np.arange(1, Np + 1))
            evaluate = ours.evaluator(q0, dq0, ref)
            U = u_prev.reshape(Nc, 4)
            u0 = np.clip(np.concatenate([U[1:], U[-1:]]).ravel(), lb, ub)
            pvec = np.concatenate([q0, dq0, ref.ravel()])
            res = None
            for _ in range(repeat):
                t0 = time.perf_counter()
                try:
                    res = solve_sqp(evaluate, u0, lb, ub, max_iter=max_iter, tol=tol)
                except Exception as err:
                    times["ours"].append(time.perf_counter() - t0)
                    errors.append(f"Np={Np} Nc={Nc} t={t:.2f}: {type(err).__name__}: {err}")
                    res = None
                    break
                times["ours"].append(time.perf_counter() - t0)
            if res is None:
                fails["ours"] += 1
                continue
            fails["ours"] += int(not res.converged or res.max_violation > 1e-6)
            u_prev = res.u
            sol_u = {}
            with _quiet_stdout():  # outside the timed calls
                for name, S in solvers.items():
                    for _ in range(repeat):
                        t0 = time.perf_counter()
                        sol = S(x0=u0, p=pvec, lbx=lb, ubx=ub, lbg=lbg, ubg=ubg)
                        times[name].append(time.perf_counter() - t0)
                    fails[name] += int(not S.stats()["success"])
                    sol_u[name] = np.asarray(sol["x"]).ravel()
            transcription = max(
                transcription, abs(float(f_cas(res.u, pvec)) - res.f) / max(abs(res.f), 1e-12)
            )
            for name, u in sol_u.items():
                ev = evaluate(u, False)
                feas = (
                    float(np.max(-ev.g, initial=0.0)) <= 1e-6
                    and np.all(u >= lb - 1e-9)
                    and np.all(u <= ub + 1e-9)
                )
                if not feas:  # not compared (the solver's own status counts it as not converged)
                    continue
                r = (res.f - ev.f) / max(abs(ev.f), 1e-12)
                rel[name].append(abs(r))
                worse[name] += int(r > 1e-6)
        row = {
            "Np": Np,
            "Nc": Nc,
            "build_s": t_build,
            "transcription": transcription,
            "fails": fails,
            "worse": worse,
            "n": len(states),
            "errors": errors,
        }
        for k, v in times.items():
            row[f"{k}_med"], row[f"{k}_p99"] = _pct(v, 50), _pct(v, 99)
        for k, v in rel.items():
            row[f"{k}_rel_max"] = max(v) if v else float("nan")
            row[f"{k}_agree"] = sum(x <= 1e-6 for x in v)
        rows.append(row)
        log(
            f"Np={Np:2d} Nc={Nc}: ours {row['ours_med'] * 1e3:.2f} ms, sqpmethod {row['sqp_med'] * 1e3:.2f} ms, "
            f"ipopt {row['ipopt_med'] * 1e3:.2f} ms (CasADi build {t_build:.2f} s)"
        )
    return rows


def table(rows: list[dict]) -> str:
    """The markdown table of :func:`run`'s rows."""
    ms = 1e3
    lines = [
        (
            "| Np | Nc | ours median / p99 [ms] | CasADi SQP+qpOASES median / p99 [ms] | IPOPT median / p99 [ms] "
            "| ours/SQP | ours/IPOPT | cost agrees (≤1e-6 rel.) SQP / IPOPT | max rel. cost diff SQP / IPOPT "
            "| ours higher by >1e-6 SQP / IPOPT | not converged ours / SQP / IPOPT |"
        ),
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        f = r["fails"]
        lines.append(
            f"| {r['Np']} | {r['Nc']} | {r['ours_med'] * ms:.2f} / {r['ours_p99'] * ms:.2f} "
            f"| {r['sqp_med'] * ms:.2f} / {r['sqp_p99'] * ms:.2f} | {r['ipopt_med'] * ms:.2f} / {r['ipopt_p99'] * ms:.2f} "
            f"| {r['ours_med'] / r['sqp_med']:.2f} | {r['ours_med'] / r['ipopt_med']:.2f} "
            f"| {r['sqp_agree']}/{r['n']} / {r['ipopt_agree']}/{r['n']} "
            f"| {r['sqp_rel_max']:.1e} / {r['ipopt_rel_max']:.1e} "
            f"| {r['worse']['sqp']} / {r['worse']['ipopt']} | {f['ours']} / {f['sqp']} / {f['ipopt']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workflow", default="paper", help="workflow file or built-in name")
    ap.add_argument(
        "--model", type=Path, default=None, help="model directory (default: first data/models/*)"
    )
    ap.add_argument(
        "--states", type=int, default=40, help="states along the path per configuration"
    )
    ap.add_argument("--repeat", type=int, default=3, help="timed solves per state and solver")
    ap.add_argument(
        "--tol", type=float, default=None, help="tolerance of all solvers (default: the workflow's)"
    )
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument(
        "--casadi-hessian",
        choices=("limited-memory", "exact"),
        default="limited-memory",
        help="Hessian of CasADi's sqpmethod",
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    ap.add_argument("--quick", action="store_true", help="Np, Nc in {5} x {1, 2} only, 6 states")
    ap.add_argument(
        "--readme", action="store_true", help="write the table into benchmarks/README.md"
    )
    a = ap.parse_args(argv)
    try:
        import casadi
    except ImportError:
        print("casadi is not installed: pip install 'nmpc-arm[bench]'", file=sys.stderr)
        return 2
    try:
        wf = load_workflow(a.workflow)
        params, source = load_params(wf, a.model, a.seed)
        arm = Arm.from_config(wf.plant, wf.controller.link_radius)
        obs = Spheres.from_config(wf.obstacles)
        states = path_states(wf, 6 if a.quick else a.states, arm, obs)
        tol = a.tol if a.tol is not None else wf.controller.tol
        configs = [(5, 1), (5, 2)] if a.quick else CONFIGS
        rows = run(wf, params, states, a.repeat, tol, a.max_iter, configs, a.casadi_hessian)
    except NmpcError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    head = (
        f"Workflow `{wf.name}` (Ts = {wf.Ts} s, {len(wf.obstacles)} obstacles, hard clearance "
        f"{wf.controller.hard_clearance}), {source}; {len(states)} states along the path x {a.repeat} "
        f"timed solves each; tolerance {tol:g}, max {a.max_iter} iterations; sqpmethod Hessian "
        f"{a.casadi_hessian}. "
        f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
        f"numpy {np.__version__}, casadi {casadi.__version__}. Max relative difference between "
        f"CasADi's cost and ours at the same point: {max(r['transcription'] for r in rows):.1e}."
    )
    errs = [e for r in rows for e in r["errors"]]
    text = head + "\n\n" + table(rows)
    if errs:
        text += (
            "\n\nExceptions raised by this project's solver (counted as not converged):\n\n"
            + "\n".join(f"* {e}" for e in errs)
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
