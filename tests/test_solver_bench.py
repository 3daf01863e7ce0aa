"""benchmarks/nmpc_solver.py and nmpc_acados.py: the CasADi and acados transcriptions give
this project's cost at the same point (each skipped without its package); the common KKT
measure; the SQP's KKT stopping test reaches it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from nmpc.controller.cost import NmpcCost
from nmpc.controller.fastpred import FastPredictor
from nmpc.controller.geometry import Arm, Spheres
from nmpc.controller.path import PolylinePath
from nmpc.controller.solver import solve_sqp
from nmpc.workflows.schema import builtin_workflow

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
import nmpc_solver as ns  # noqa: E402

HAVE_CASADI = importlib.util.find_spec("casadi") is not None
HAVE_ACADOS = importlib.util.find_spec("acados") is not None


def _problem(Np: int, Nc: int, n_points: int, rng: np.random.Generator):
    """Paper workflow, random weights: the pieces and ``n_points`` (q0, dq0, ref, u)."""
    wf = builtin_workflow("paper")
    params = ns.random_params(wf, seed=3)
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    obs = Spheres.from_config(wf.obstacles)
    cfg = wf.controller.model_copy(update={"Np": Np, "Nc": Nc})
    ours = ns.Ours(FastPredictor(params), NmpcCost(cfg, arm, obs), Np, Nc)
    path = PolylinePath.from_config(wf.path)
    pts = []
    for t, q0, dq0 in ns.path_states(wf, 4, arm, obs)[:n_points]:
        ref = path.reference(t + wf.Ts * np.arange(1, Np + 1))
        pts.append((q0, dq0, ref, rng.uniform(-3.0, 3.0, 4 * Nc)))
    return wf, params, arm, obs, cfg, ours, pts


def test_kkt_measure_on_a_bound_constrained_quadratic() -> None:
    """min ½|u - c|² on a box: stationarity 0 at the clipped point, the bound's multiplier
    found; off the optimum the residual is the free gradient."""

    class Ev:
        def __init__(self, u, c):
            self.g = np.zeros(0)
            self._grad = u - c

        def derivatives(self):
            return self._grad, None, np.zeros((0, self._grad.size))

    c = np.array([2.0, 0.5])
    lb, ub = -np.ones(2), np.ones(2)
    u = np.clip(c, lb, ub)
    st, co, fe = ns.kkt(Ev(u, c), u, lb, ub)
    assert st < 1e-12 and co < 1e-12 and fe == 0.0
    u2 = np.array([1.0, 0.0])
    st, co, _ = ns.kkt(Ev(u2, c), u2, lb, ub)
    assert st == pytest.approx(0.5) and co < 1e-12


def test_sqp_kkt_stop_meets_the_common_measure(rng: np.random.Generator) -> None:
    wf, params, arm, obs, cfg, ours, pts = _problem(5, 2, 3, rng)
    lb, ub = np.full(8, -cfg.V_max), np.full(8, cfg.V_max)
    for q0, dq0, ref, _ in pts:
        evaluate = ours.evaluator(q0, dq0, ref)
        res = solve_sqp(evaluate, np.zeros(8), lb, ub, max_iter=200, kkt_tol=1e-7)
        if not res.converged:
            continue
        st, co, fe = ns.kkt(evaluate(res.u, True), res.u, lb, ub)
        assert fe <= 1e-9 and st <= 1e-6 and co <= 1e-6


@pytest.mark.skipif(not HAVE_CASADI, reason="casadi (the bench extra) is not installed")
def test_casadi_transcription_gives_our_cost(rng: np.random.Generator) -> None:
    import casadi as ca

    for Np, Nc in ((5, 1), (4, 2)):
        wf, params, arm, obs, cfg, ours, pts = _problem(Np, Nc, 3, rng)
        nlp, lbg, ubg, ggn = ns.casadi_nlp(params, wf, cfg, arm, obs, Np, Nc)
        F = ca.Function("F", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
        for q0, dq0, ref, u in pts:
            ev = ours.evaluator(q0, dq0, ref)(u, False)
            f, g = F(u, np.concatenate([q0, dq0, ref.ravel()]))
            assert abs(float(f) - ev.f) <= 1e-9 * abs(ev.f)
            g = np.asarray(g).ravel()
            nv = 4 * Np  # ours: dq_max - dq, dq_max + dq, clearance - bound
            dq = g[:nv]
            assert np.allclose(np.concatenate([ev.g[:nv], ev.g[nv : 2 * nv]]),
                               np.concatenate([ubg[:nv] - dq, dq - lbg[:nv]]), atol=1e-10)  # fmt: skip
            assert np.allclose(ev.g[2 * nv :], g[nv:] - lbg[nv:], atol=1e-10)


@pytest.mark.skipif(not HAVE_ACADOS, reason="acados (comma-deps-acados) is not installed")
def test_acados_transcription_gives_our_cost(rng: np.random.Generator) -> None:
    """The acados model's discrete dynamics rolled out over the held inputs and its stage
    costs at x_1..x_N (eq. 10 as EXTERNAL and as CONVEX_OVER_NONLINEAR) sum to our cost; its
    h rows are our clearances. No solver is generated (no compiler run)."""
    import casadi as ca
    import nmpc_acados as na

    for Np, Nc in ((5, 5), (5, 2)):
        wf, params, arm, obs, cfg, ours, pts = _problem(Np, Nc, 2, rng)
        for variant in ("eq10-exact", "eq10-ggn"):
            m = na.acados_model(params, cfg, arm, obs, Np, Nc, variant)
            step = ca.Function("step", [m.x, m.u], [m.disc_dyn_expr])
            if variant == "eq10-exact":
                cost = m.cost_expr_ext_cost
            else:
                cost = ca.substitute(m.cost_psi_expr, m.cost_r_in_psi_expr, m.cost_y_expr)
            stage = ca.Function("stage", [m.x, m.p], [cost, m.con_h_expr])
            hold = np.minimum(np.arange(Np), Nc - 1)
            for q0, dq0, ref, u in pts:
                ev = ours.evaluator(q0, dq0, ref)(u, False)
                x = np.concatenate([q0, dq0, np.zeros(m.x.numel() - 8)])
                V = u.reshape(Nc, 4)[hold]
                f, h = 0.0, []
                for j in range(Np):
                    x = np.asarray(step(x, V[j])).ravel()
                    fj, hj = stage(x, ref[j])
                    f += float(fj)
                    h.append(np.asarray(hj).ravel())
                assert abs(f - ev.f) <= 1e-9 * abs(ev.f)
                nv = 4 * Np
                n_c = 3 * len(obs) * Np
                assert np.allclose(np.concatenate(h) - cfg.min_clearance,
                                   ev.g[2 * nv : 2 * nv + n_c], atol=1e-10)  # fmt: skip


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_ACADOS, reason="acados (comma-deps-acados) is not installed")
def test_acados_solver_cost_is_ours(rng: np.random.Generator, tmp_path: Path) -> None:
    """A generated acados solver (gcc: tens of seconds) loaded as the benchmark loads it has
    our cost at that point, up to its constant stage-0 term."""
    import nmpc_acados as na

    na.ensure_env()
    Np, Nc = 4, 2
    wf, params, arm, obs, cfg, ours, pts = _problem(Np, Nc, 1, rng)
    ocp = na.acados_ocp(
        params, cfg, arm, obs, Np, Nc, "eq10-exact", False, 1e-6, 1e-8, 50,
        "FULL_CONDENSING_QPOASES", "PROJECT", 1e-8,
    )  # fmt: skip
    ocp.code_export_directory = str(tmp_path / "code")
    A = na.AcadosRun(ocp, tmp_path / "ocp.json", Np, Nc, FastPredictor(params), False)
    q0, dq0, ref, u = pts[0]
    A.load(q0, dq0, ref, u)
    import casadi as ca

    m = ocp.model
    c0 = float(ca.Function("c", [m.x, m.u, m.p], [m.cost_expr_ext_cost])(
        np.concatenate([q0, dq0, np.zeros(m.x.numel() - 8)]), u[:4], ref[0]))  # fmt: skip
    f = ours.evaluator(q0, dq0, ref)(u, False).f
    assert abs(A.solver.get_cost() - c0 - f) <= 1e-9 * abs(f)
