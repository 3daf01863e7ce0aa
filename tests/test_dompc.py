"""The ``dompc`` controller (do-mpc as an NMPC peer): its do-mpc NLP has this project's cost
and constraints at the same point, and it runs in closed loop on the plant. Skipped without
the ``dompc`` extra."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("do_mpc")

import casadi as ca
from _model_data import make_dataset, small_workflow

from nmpc.controller.closed_loop import simulate
from nmpc.controller.dompc import DoMpcController
from nmpc.controller.fastpred import FastPredictor
from nmpc.controller.geometry import Arm, Spheres
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.controller.solver import solve_sqp
from nmpc.controller.train import train
from nmpc.data.runlog import read_run
from nmpc.workflows.schema import builtin_workflow, parse_workflow

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import nmpc_solver as ns


def _controllers(name: str, Np: int, Nc: int):
    """do-mpc's and ours on the workflow ``name`` with (Np, Nc), seeded random nets, the
    joint-position bounds of the ``[collect]`` box; and the path states of one lap."""
    wf = builtin_workflow(name)
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    obs = Spheres.from_config(wf.obstacles)
    cfg = wf.controller.model_copy(
        update={
            "Np": Np,
            "Nc": Nc,
            "q_min_deg": wf.collect.q_low_deg,
            "q_max_deg": wf.collect.q_high_deg,
        }
    )
    pred = FastPredictor(ns.random_params(wf, seed=3))
    path = PolylinePath.from_config(wf.path)
    dompc = DoMpcController(cfg, path, obs, pred, wf.Ts, arm=arm)
    ours = NMPC(cfg, path, obs, pred, wf.Ts, arm=arm)
    return wf, path, pred, dompc, ours, ns.path_states(wf, 4, arm, obs)


@pytest.mark.parametrize(("name", "Np", "Nc"), [("paper", 5, 1), ("paper", 5, 2), ("fast", 10, 2)])
def test_do_mpc_nlp_is_our_problem(name, Np, Nc, rng):
    """At a point (state, held input sequence, references) the do-mpc NLP's objective is our
    eq. 10 cost (1e-9 relative); its dynamics and move-blocking rows vanish on our nets'
    rollout; its clearance rows and its state bounds on x_1..x_Np are our constraint rows,
    also with a safety-tube margin and a tightened joint box."""
    wf, path, pred, dompc, ours, states = _controllers(name, Np, Nc)
    mpc = dompc.mpc
    nlp = mpc.nlp
    F = ca.Function("F", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]])
    lbg = np.asarray(mpc.nlp_cons_lb).ravel()
    ubg = np.asarray(mpc.nlp_cons_ub).ravel()
    eq = (lbg == 0.0) & (ubg == 0.0)
    clr = (lbg == -np.inf) & (ubg == 0.0)
    M = len(dompc.obstacles)
    assert eq.sum() == 8 + 8 * Np + 4 * (Np - Nc) and clr.sum() == 3 * M * Np
    hold = np.minimum(np.arange(Np), Nc - 1)
    nv = 4 * Np
    for i, (t, q0, dq0) in enumerate(states):
        if i == 2:  # the tubes: a clearance margin and a tighter joint box
            dompc.cost.set_clearance_margin(0.013)
            dompc.cost.set_joint_margin(np.radians([1.0, 2.0, 0.5, 3.0]))
        ref = path.reference(t + wf.Ts * np.arange(1, Np + 1))
        u = rng.uniform(-8.0, 8.0, 4 * Nc)
        V = u.reshape(Nc, 4)[hold]
        qp, dqp = pred.rollout(q0, dq0, V)
        ev = dompc.cost.evaluate(qp, dqp, ref)
        dompc.set_parameters(ref)
        x = mpc.opt_x(0)
        x["_x", 0, 0, -1] = np.concatenate([q0, dq0])
        for k in range(Np):
            x["_x", k + 1, 0, -1] = np.concatenate([qp[k], dqp[k]])
            x["_u", k, 0] = V[k]
        p = mpc.opt_p(0)
        p["_x0"] = np.concatenate([q0, dq0])
        p["_tvp"] = dompc._tvp["_tvp"]
        f, g = F(x, p)
        assert abs(float(f) - ev.f) <= 1e-9 * abs(ev.f), (float(f), ev.f)
        g = np.asarray(g).ravel()
        assert np.max(np.abs(g[eq])) <= 1e-12
        n_c = 3 * M * Np
        assert np.allclose(-g[clr], ev.g[2 * nv : 2 * nv + n_c], rtol=0, atol=1e-12)
        # state bounds on x_1..x_Np (x_0, the measurement, is not bounded), our rows' order
        lbx, ubx = mpc._lb_opt_x, mpc._ub_opt_x
        assert np.all(np.isinf(np.asarray(lbx["_x", 0, 0, -1]))), "x_0 must stay unbounded"
        xs = np.array([np.concatenate([qp[k], dqp[k]]) for k in range(Np)])
        lo = np.array([np.asarray(lbx["_x", k + 1, 0, -1]).ravel() for k in range(Np)])
        hi = np.array([np.asarray(ubx["_x", k + 1, 0, -1]).ravel() for k in range(Np)])
        rows = np.concatenate(
            [
                (hi - xs)[:, 4:].ravel(),  # dq_max - dq
                (xs - lo)[:, 4:].ravel(),  # dq + dq_max
                (hi - xs)[:, :4].ravel(),  # q_hi - q
                (xs - lo)[:, :4].ravel(),  # q - q_lo
            ]
        )
        ours_rows = np.concatenate([ev.g[: 2 * nv], ev.g[2 * nv + n_c :]])
        assert np.allclose(rows, ours_rows, rtol=0, atol=1e-12)
        ulo = np.asarray(lbx["_u", 0, 0]).ravel()
        assert np.array_equal(ulo, -np.asarray(ours.ub[:4]))


def test_do_mpc_step_is_a_local_optimum_of_ours():
    """One solve per state: do-mpc's inputs are feasible for our constraints, and our SQP
    started there finds no lower cost (1e-6 relative): a local optimum of our problem."""
    wf, path, pred, dompc, ours, states = _controllers("paper", 5, 2)
    ev_of = ns.Ours(pred, dompc.cost, 5, 2)
    for t, q0, dq0 in states[:3]:
        r = dompc.step(t, q0, dq0)
        assert r.status == "ok" and r.converged, (r.status, r.solver_status)
        assert r.V_seq.shape == (2, 4) and r.solve_time_s > 0
        assert np.all(np.abs(r.V_seq) <= wf.controller.V_max)
        evaluate = ev_of.evaluator(q0, dq0, r.ref)
        u = r.V_seq.ravel()
        assert evaluate(u, False).f == pytest.approx(r.cost, rel=1e-12)
        res = solve_sqp(evaluate, u, ours.lb, ours.ub, max_iter=100, kkt_tol=1e-7)
        assert res.f >= r.cost * (1.0 - 1e-6), (res.f, r.cost)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    ds = make_dataset(tmp_path_factory.mktemp("d") / "ds.parquet", episodes=4, steps=40)
    return train(ds, small_workflow(max_epochs=2), tmp_path_factory.mktemp("m") / "m", quiet=True)


def test_closed_loop_on_the_plant(model_dir, tmp_path):
    """A short paper-workflow run: finite voltages inside the bounds, do-mpc's solve times in
    the log, and the kind recorded."""
    data = builtin_workflow("paper").to_dict()
    data["scenarios"] = {"nominal": {"duration_s": 2.0}}
    data["simulate"]["scenarios"] = ["nominal"]
    data["checks"]["min_learning_gain"] = {}  # its scenario is gone
    wf = parse_workflow(data)
    log = read_run(simulate(wf, model_dir, "nominal", "dompc", tmp_path / "run.mcap", quiet=True))
    c = log.control
    assert len(c.t) == 4 and log.metadata["controller"] == "dompc"
    assert np.all(np.isfinite(c.V)) and np.all(np.abs(c.V) <= wf.controller.V_max + 1e-12)
    assert np.all(c.solve_time_s > 0) and np.all(np.isfinite(c.cost))
    assert not [e for e in log.events if e.kind == "solver_fallback"]
