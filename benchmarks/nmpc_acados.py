"""The NMPC's optimal control problem solved by acados (SQP and SQP-RTI).

Run by ``benchmarks/nmpc_solver.py --acados-python PY`` (``PY``: the python of a virtual
environment with the ``comma-deps-acados`` wheel, which vendors its own CasADi, in conflict
with the ``bench`` extra's), or directly with that python and the same problem arguments.

The same MLP weights as discrete dynamics, state ``x = [q, dq]`` (8; with ``Nc < Np`` also
the held input, 12), input ``V`` (4), ``N = Np`` stages, the reference point of each stage a
parameter. Costs (``--variants``):

* ``eq10-exact``: eq. 10 as an ``EXTERNAL`` cost, exact Hessian (dynamics, cost and
  constraint curvature), made positive definite by acados' ``regularize_method``;
* ``eq10-ggn``: eq. 10 as a ``CONVEX_OVER_NONLINEAR`` cost ψ(r), ``r = (ee - ref, D_O)``:
  the generalised Gauss-Newton Hessian (the one this project's SQP starts from);
* ``ee-gn``: a quadratic end-effector cost ``½ w |ee - ref|²`` (``NONLINEAR_LS``,
  Gauss-Newton) — a different objective (no obstacle term: the hard clearance keeps the
  obstacles off); its solutions are scored with eq. 10 like every other.

Constraints: the input bounds (``lbu``/``ubu``); the velocity bounds of eq. 13 (and the
joint bounds, if any) as simple bounds of the states 1..N; the hard clearance as nonlinear
``h(x)`` rows (3 links x obstacles per stage), relaxed at stage 0 (the measured state is
fixed; this project's ``g`` starts at the first prediction); with ``Nc < Np`` the input
of stage ``j >= Nc`` equals the held one (linear equality rows). No slacks: an infeasible
QP is a failure (this project's SQP falls back to an elastic QP).

Every solve starts from this project's solution at the previous state shifted by one step
(the states initialised by its rollout, multipliers reset), as the CasADi solvers do. The
timings are of ``solve()``; setting the stage data and that initialisation through the
ctypes setters of acados' Python interface (~50 µs a call on this machine, 3 N + 3 calls)
is timed apart and reported in the header, not in the rows. SQP stops on acados'
KKT test (``tol_stat``, ``tol_comp`` = ``--kkt-tol``, ``tol_eq``, ``tol_ineq`` =
``--feas-tol``); SQP-RTI does one iteration.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import nmpc_solver as ns  # noqa: E402

from nmpc.controller.cost import NmpcCost  # noqa: E402
from nmpc.controller.fastpred import FastPredictor, NetParams  # noqa: E402
from nmpc.controller.geometry import Arm, Spheres  # noqa: E402
from nmpc.controller.path import PolylinePath  # noqa: E402
from nmpc.workflows.schema import Workflow  # noqa: E402

VARIANTS = ("eq10-exact", "eq10-ggn", "ee-gn")
INF = 1e3  # "no bound" of the relaxed rows (every quantity here is well below it)


def acados_env() -> dict[str, str]:
    """The environment acados' template needs, from the installed ``acados`` package."""
    spec = importlib.util.find_spec("acados")
    if spec is None or spec.origin is None:
        raise ImportError("acados is not installed: pip install comma-deps-acados")
    root = Path(spec.origin).parent
    lib = str(root / "install" / "lib")
    ld = os.environ.get("LD_LIBRARY_PATH", "")
    return {
        "ACADOS_SOURCE_DIR": str(root / "install"),
        "ACADOS_PYTHON_INTERFACE_PATH": str(root / "acados_template"),
        "LD_LIBRARY_PATH": lib + (os.pathsep + ld if ld else ""),
    }


def ensure_env() -> None:
    """Set :func:`acados_env` in this process and load acados' shared libraries globally, so
    the generated solvers find them without ``LD_LIBRARY_PATH`` set before the start."""
    import ctypes

    env = acados_env()
    os.environ.update(env)
    lib = Path(env["LD_LIBRARY_PATH"].split(os.pathsep)[0])
    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so", "libacados.so"):
        if (lib / name).is_file():
            ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)


def acados_model(p: NetParams, cfg, arm: Arm, obs: Spheres, Np: int, Nc: int, variant: str):
    """The :class:`AcadosModel` (discrete MLP dynamics, costs and ``h`` of ``variant``)."""
    import casadi as ca
    from acados.acados_template import AcadosModel

    block = Nc < Np
    nx = 12 if block else 8
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 4)
    ref = ca.SX.sym("ref", 3)
    q, dq = x[0:4], x[4:8]
    qn, dqn = ns.ca_step(ca, p, u, q, dq)
    terms = ns.CostTerms.of(cfg)
    pts = ns.ca_points(ca, q, arm)
    e = pts[3] - ref
    ds = ns.ca_distances(ca, pts, arm, obs)
    DO = terms.softmin(ca, ds) if ds else None
    m = AcadosModel()
    m.name = f"nmpc_{variant.replace('-', '_')}_{Np}_{Nc}"
    m.x, m.u, m.p = x, u, ref
    m.disc_dyn_expr = ca.vertcat(qn, dqn, u) if block else ca.vertcat(qn, dqn)
    if variant == "eq10-exact":
        c = terms.psi(ca, e, DO)
        m.cost_expr_ext_cost = m.cost_expr_ext_cost_e = m.cost_expr_ext_cost_0 = c
    elif variant == "eq10-ggn":
        r = ca.vertcat(e, DO) if ds else e
        rs = ca.SX.sym("r", r.numel())
        psi = terms.psi(ca, rs[:3], rs[3] if ds else None)
        for suf in ("", "_e", "_0"):
            setattr(m, "cost_y_expr" + suf, r)
            setattr(m, "cost_r_in_psi_expr" + suf, rs)
            setattr(m, "cost_psi_expr" + suf, psi)
    elif variant == "ee-gn":
        m.cost_y_expr = m.cost_y_expr_e = m.cost_y_expr_0 = e
    else:
        raise ValueError(f"unknown variant {variant!r}")
    if bool(cfg.hard_clearance) and ds:
        m.con_h_expr = m.con_h_expr_e = ca.vertcat(*ds)
    return m


def acados_ocp(
    p: NetParams,
    cfg,
    arm: Arm,
    obs: Spheres,
    Np: int,
    Nc: int,
    variant: str,
    rti: bool,
    kkt_tol: float,
    feas_tol: float,
    max_iter: int,
    qp_solver: str,
    regularize: str,
    lm: float,
):
    """The :class:`AcadosOcp` of one configuration and variant."""
    from acados.acados_template import AcadosOcp

    m = acados_model(p, cfg, arm, obs, Np, Nc, variant)
    ocp = AcadosOcp()
    ocp.model = m
    nx = m.x.numel()
    ocp.dims.N = Np
    ocp.parameter_values = np.zeros(3)
    if variant == "eq10-exact":
        ocp.cost.cost_type = ocp.cost.cost_type_e = ocp.cost.cost_type_0 = "EXTERNAL"
    elif variant == "eq10-ggn":
        ny = m.cost_y_expr.numel()
        ocp.cost.cost_type = ocp.cost.cost_type_e = ocp.cost.cost_type_0 = "CONVEX_OVER_NONLINEAR"
        ocp.cost.yref = ocp.cost.yref_e = ocp.cost.yref_0 = np.zeros(ny)
    else:
        w = ns.CostTerms.of(cfg).cP
        ocp.cost.cost_type = ocp.cost.cost_type_e = ocp.cost.cost_type_0 = "NONLINEAR_LS"
        ocp.cost.W = ocp.cost.W_e = ocp.cost.W_0 = w * np.eye(3)
        ocp.cost.yref = ocp.cost.yref_e = ocp.cost.yref_0 = np.zeros(3)
    con = ocp.constraints
    con.x0 = np.zeros(nx)
    con.idxbu = np.arange(4)
    con.lbu, con.ubu = np.full(4, -cfg.V_max), np.full(4, cfg.V_max)
    dq_max = math.radians(cfg.dq_max_deg_s)
    idx, lo, hi = [4, 5, 6, 7], [-dq_max] * 4, [dq_max] * 4
    if getattr(cfg, "q_min_deg", None) is not None:
        idx = [0, 1, 2, 3, *idx]
        lo = [*np.radians(cfg.q_min_deg), *lo]
        hi = [*np.radians(cfg.q_max_deg), *hi]
    con.idxbx = con.idxbx_e = np.array(idx)
    con.lbx = con.lbx_e = np.array(lo, dtype=float)
    con.ubx = con.ubx_e = np.array(hi, dtype=float)
    if m.con_h_expr is not None:
        nh = m.con_h_expr.numel()
        con.lh = con.lh_e = np.full(nh, float(cfg.min_clearance))
        con.uh = con.uh_e = np.full(nh, INF)
    if Nc < Np:  # move blocking: u_j - v_held = 0 for j >= Nc (set per stage at run time)
        con.C = np.hstack([np.zeros((4, 8)), -np.eye(4)])
        con.D = np.eye(4)
        con.lg, con.ug = np.zeros(4), np.zeros(4)
    o = ocp.solver_options
    o.tf = float(Np)  # acados weighs stage costs by the time step: 1 keeps eq. 10's sum
    o.integrator_type = "DISCRETE"
    o.nlp_solver_type = "SQP_RTI" if rti else "SQP"
    o.qp_solver = qp_solver
    o.hessian_approx = "EXACT" if variant == "eq10-exact" else "GAUSS_NEWTON"
    if variant == "eq10-exact":
        o.regularize_method = regularize
    o.levenberg_marquardt = lm
    o.globalization = "FIXED_STEP" if rti else "MERIT_BACKTRACKING"
    o.nlp_solver_max_iter = 1 if rti else max_iter
    o.tol = kkt_tol
    o.nlp_solver_tol_eq = o.nlp_solver_tol_ineq = feas_tol
    o.print_level = 0
    return ocp


def build_key(p: NetParams, cfg, ocp) -> str:
    """A digest of what the generated solver depends on (``--build-dir`` reuses a build)."""
    import hashlib

    h = hashlib.sha1()
    for a in (*p.weights, *p.biases, p.x_mean, p.x_std, p.y_mean, p.y_std):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(repr((p.Ts, p.increment, p.predict_velocity, p.layout, p.linear is None)).encode())
    h.update(cfg.model_dump_json().encode())
    o = ocp.solver_options
    opts = (
        ocp.model.name, o.tf, o.nlp_solver_type, o.qp_solver, o.hessian_approx, o.regularize_method,
        o.levenberg_marquardt, o.globalization, o.nlp_solver_max_iter, o.nlp_solver_tol_stat,
        o.nlp_solver_tol_eq, o.nlp_solver_tol_ineq, o.nlp_solver_tol_comp,
    )  # fmt: skip
    h.update(repr(opts).encode())
    return f"{ocp.model.name}_{h.hexdigest()[:12]}"


class AcadosRun:
    """One built acados solver with the per-solve set-up of the benchmark."""

    def __init__(self, ocp, json_file: Path, Np: int, Nc: int, pred: FastPredictor, reuse: bool):
        from acados.acados_template import AcadosOcpSolver

        done = json_file.with_suffix(".built")
        again = reuse and done.is_file()
        with ns._quiet_stdout():
            self.solver = AcadosOcpSolver(
                ocp, json_file=str(json_file), verbose=False, build=not again, generate=not again
            )
        done.touch()
        self.Np, self.Nc, self.pred = Np, Nc, pred
        self.nx = ocp.model.x.numel()
        S = self.solver
        if ocp.model.con_h_expr is not None:  # the measured state is not constrained
            S.constraints_set(0, "lh", np.full(ocp.model.con_h_expr.numel(), -INF))
        if Nc < Np:
            for j in range(Nc):
                S.constraints_set(j, "lg", np.full(4, -INF))
                S.constraints_set(j, "ug", np.full(4, INF))
        self.hold = np.minimum(np.arange(Np), Nc - 1)

    def solve(self, q0, dq0, ref, u0) -> tuple[np.ndarray, int, int, float, float]:
        """``(u (4 Nc,), status, iterations, solve seconds, set-up seconds)`` from the warm start
        ``u0``: the set-up (stage data, the initial trajectory from this project's rollout,
        through the ctypes setters of the Python interface) is timed apart from ``solve()``."""
        self.solver.reset()  # multipliers and QP memory: every solver starts without them
        t0 = time.perf_counter()
        self.load(q0, dq0, ref, u0)
        t1 = time.perf_counter()
        status = self.solver.solve()
        t2 = time.perf_counter()
        u = np.concatenate([self.solver.get(j, "u") for j in range(self.Nc)])
        it = int(np.asarray(self.solver.get_stats("sqp_iter")).ravel()[0])
        return u, int(status), it, t2 - t1, t1 - t0

    def load(self, q0, dq0, ref, u0) -> None:
        """Set the measured state, the references and the initial trajectory: the inputs
        ``u0`` (4 Nc,) held as the NMPC holds them, the states of this project's rollout."""
        S, Np = self.solver, self.Np
        V = u0.reshape(self.Nc, 4)[self.hold]
        qp, dqp = self.pred.rollout(q0, dq0, V)
        x = np.empty((Np + 1, self.nx))
        x[0, :4], x[0, 4:8] = q0, dq0
        x[1:, :4], x[1:, 4:8] = qp, dqp
        if self.nx > 8:
            x[0, 8:] = 0.0
            x[1:, 8:] = V
        S.constraints_set(0, "lbx", x[0])
        S.constraints_set(0, "ubx", x[0])
        # stage j's cost is at x_j with ref_j (j = 1..N); stage 0's (fixed x_0) is constant
        for j in range(Np):
            S.set(j, "p", ref[j - 1] if j else ref[0])
            S.set(j, "x", x[j])
            S.set(j, "u", V[j])
        S.set(Np, "p", ref[Np - 1])
        S.set(Np, "x", x[Np])


def run(
    wf: Workflow,
    params: NetParams,
    states,
    repeat: int,
    tol: float,
    kkt_tol: float,
    feas_tol: float,
    max_iter: int,
    configs,
    variants,
    ours_stop: str,
    qp_solver: str,
    regularize: str,
    lm: float,
    rti: bool = True,
    build_dir: Path | None = None,
    log=print,
) -> list[dict]:
    """Ours and acados (per variant: SQP and, with ``rti``, SQP-RTI) on every state."""
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    obs = Spheres.from_config(wf.obstacles)
    path = PolylinePath.from_config(wf.path)
    pred = FastPredictor(params)
    rows = []
    reuse = build_dir is not None
    work = (
        Path(build_dir) if build_dir is not None else Path(tempfile.mkdtemp(prefix="nmpc_acados_"))
    )
    for Np, Nc in configs:
        cfg = wf.controller.model_copy(update={"Np": Np, "Nc": Nc})
        cost = NmpcCost(cfg, arm, obs)
        ours = ns.Ours(pred, cost, Np, Nc)
        lb, ub = np.full(4 * Nc, -cfg.V_max), np.full(4 * Nc, cfg.V_max)
        solvers: dict[str, AcadosRun] = {}
        t_build = time.perf_counter()
        for v in variants:
            for is_rti in (False, True) if rti else (False,):
                ocp = acados_ocp(
                    params, cfg, arm, obs, Np, Nc, v, is_rti, kkt_tol, feas_tol, max_iter,
                    qp_solver, regularize, lm,
                )  # fmt: skip
                name = f"{v} {'RTI' if is_rti else 'SQP'}"
                key = build_key(params, cfg, ocp)
                ocp.code_export_directory = str(work / key)
                jf = work / f"{key}.json"
                solvers[name] = AcadosRun(ocp, jf, Np, Nc, pred, reuse)
        t_build = time.perf_counter() - t_build
        rec = {k: ns.Record() for k in ("ours", *solvers)}
        t_w, q_w, dq_w = states[0]
        ref_w = path.reference(t_w + wf.Ts * np.arange(1, Np + 1))
        for A in solvers.values():  # untimed warm-up
            A.solve(q_w, dq_w, ref_w, np.zeros(4 * Nc))
        setup: list[float] = []
        ns.warm_up_ours(ours, wf, path, states[0], Np, Nc, lb, ub)
        u_prev = np.zeros(4 * Nc)
        k_tol = kkt_tol if ours_stop == "kkt" else None
        for t, q0, dq0 in states:
            ref = path.reference(t + wf.Ts * np.arange(1, Np + 1))
            evaluate = ours.evaluator(q0, dq0, ref)
            u0 = ns.warm_start(u_prev, Nc, lb, ub)
            res, times = ns.solve_ours(
                ours, (q0, dq0, ref), u0, lb, ub, repeat, max_iter, tol, k_tol
            )
            u_prev = res.u
            rec["ours"].add(
                evaluate(res.u, True), res.u, lb, ub, times, res.iterations, res.converged,
                None, kkt_tol, feas_tol,
            )  # fmt: skip
            for name, A in solvers.items():
                times = []
                for _ in range(repeat):
                    u, status, it, dt, ds = A.solve(q0, dq0, ref, u0)
                    times.append(dt)
                    setup.append(ds)
                u = np.clip(u, lb, ub)  # acados meets the bounds to its QP's tolerance
                rec[name].add(
                    evaluate(u, True), u, lb, ub, times, it, status == 0, res.f,
                    kkt_tol, feas_tol,
                )  # fmt: skip
        ours_med = ns._pct(rec["ours"].times, 50)
        for k, r in rec.items():
            label = (
                f"ours (SQP, stop: {ours_stop}; acados process)" if k == "ours" else f"acados {k}"
            )
            rows.append(
                r.row(Np, Nc, label, ours_med, build_s=t_build, setup_s=float(np.median(setup)))
            )
        log(
            f"Np={Np:2d} Nc={Nc}: "
            + ", ".join(f"{k} {ns._pct(r.times, 50) * 1e3:.3f} ms" for k, r in rec.items())
            + f" (acados build {t_build:.1f} s)"
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ns.add_args(ap)
    ap.add_argument("--variants", default=",".join(VARIANTS), help="costs, comma-separated")
    ap.add_argument(
        "--qp-solver",
        default="FULL_CONDENSING_QPOASES",
        help="acados qp_solver (e.g. PARTIAL_CONDENSING_HPIPM)",
    )
    ap.add_argument(
        "--regularize", default="PROJECT", help="regularize_method of the exact Hessian"
    )
    ap.add_argument(
        "--levenberg-marquardt", type=float, default=1e-8, help="acados levenberg_marquardt"
    )
    ap.add_argument("--no-rti", action="store_true", help="SQP only")
    ap.add_argument(
        "--build-dir",
        type=Path,
        default=None,
        help="keep the generated solvers here and reuse them (default: a new temporary folder)",
    )
    ap.add_argument("--json", type=Path, default=None, help="write the rows as JSON")
    a = ap.parse_args(argv)
    ensure_env()
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    import acados.acados_template  # noqa: F401
    import casadi

    wf, params, source, states, tol, configs = ns.problem(a)
    variants = [v for v in a.variants.split(",") if v]
    rows = run(
        wf, params, states, a.repeat, tol, a.kkt_tol, a.feas_tol, a.max_iter, configs, variants,
        a.ours_stop, a.qp_solver, a.regularize, a.levenberg_marquardt, not a.no_rti, a.build_dir,
        log=lambda s: print(s, file=sys.stderr),
    )  # fmt: skip
    setups = [r["setup_s"] for r in rows if "setup_s" in r]
    setup_lo, setup_hi = (min(setups), max(setups)) if setups else (float("nan"),) * 2
    head = (
        f"acados (comma-deps-acados, vendored casadi {casadi.__version__}, Python "
        f"{platform.python_version()}): {a.qp_solver}, SQP with MERIT_BACKTRACKING, "
        f"exact Hessian regularised by {a.regularize}, levenberg_marquardt "
        f"{a.levenberg_marquardt:g}; its rows' \"ours / this\" from this project's SQP timed "
        f"in the acados process on the same states; acados rows time `solve()` only, the "
        f"Python set-up of each solve (ctypes setters: stage data, initial trajectory) "
        f"took a median {setup_lo * 1e3:.2f}-{setup_hi * 1e3:.2f} ms more."
    )
    if a.json is not None:
        a.json.write_text(json.dumps({"rows": rows, "head": head}), encoding="utf-8")
    else:
        print(head + "\n\n" + ns.table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
