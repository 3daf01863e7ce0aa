"""The compiled rollout + cost kernels against the numpy code they replace: random
weights, states and inputs, several horizons, with and without obstacles, hard
clearance and joint-position bounds, and every network variant (increment or
absolute targets, with or without a velocity output)."""

from __future__ import annotations

import numpy as np
import pytest
from _nets import random_params as _params

from nmpc import NmpcError
from nmpc.controller import fastpred
from nmpc.controller.cost import NmpcCost
from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.geometry import Arm, Spheres
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import ControllerConfig

pytestmark = pytest.mark.skipif(
    fastpred._kernels() is None, reason="numba not installed or switched off"
)

OBS = Spheres(
    np.array([[0.35, -0.1, 0.6], [0.5, 0.2, 0.2], [0.1, 0.3, 0.5]]), np.array([0.08, 0.06, 0.07])
)
NO_OBS = Spheres(np.zeros((0, 3)), np.zeros(0))
HORIZONS = [(1, 1), (5, 1), (5, 2), (5, 5), (10, 3)]


def _close(a: np.ndarray, b: np.ndarray, rel: float = 1e-12) -> bool:
    """Norm-wise relative agreement (the arrays' largest entry sets the scale)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    scale = max(float(np.max(np.abs(b), initial=0.0)), 1e-300)
    return bool(np.max(np.abs(a - b), initial=0.0) <= rel * scale)


def _state(rng: np.random.Generator):
    q0 = np.radians([-10.0, 50.0, -70.0, -40.0]) + rng.normal(0, 0.2, 4)
    return q0, rng.normal(0, 0.3, 4)


@pytest.mark.parametrize(
    "increment,velocity", [(True, False), (False, False), (True, True), (False, True)]
)
@pytest.mark.parametrize("Np", [1, 5, 10])
@pytest.mark.parametrize(
    "inputs,linear",
    [("paper", False), ("all_voltages", False), ("all_voltages", True), ("paper", True)],
)
def test_rollout_kernel_equals_numpy(
    rng: np.random.Generator, increment: bool, velocity: bool, Np: int, inputs: str, linear: bool
) -> None:
    for _ in range(3):
        pred = FastPredictor(
            _params(rng, increment=increment, velocity=velocity, inputs=inputs, linear=linear)
        )
        q0, dq0 = _state(rng)
        V = rng.uniform(-24, 24, (Np, 4))
        s, Vc = pred._check(q0, dq0, V)
        ref_q, ref_dq = pred._rollout_numpy(s, Vc)
        ref_j = pred._rollout_jac_numpy(s, Vc)
        q, dq = pred.rollout(q0, dq0, V)
        jq, jdq, jQ, jD = pred.rollout_jac(q0, dq0, V)
        for a, b in [
            (q, ref_q),
            (dq, ref_dq),
            (jq, ref_j[0]),
            (jdq, ref_j[1]),
            (jQ, ref_j[2]),
            (jD, ref_j[3]),
        ]:
            assert _close(a, b)


def test_deeper_nets_keep_the_numpy_path(rng: np.random.Generator) -> None:
    pred = FastPredictor(_params(rng, hidden=(6, 5)))
    assert pred._kernel_params is None
    cfg = ControllerConfig(Np=5, Nc=1)
    assert NmpcCost(cfg, Arm(), OBS).fused(pred, 1) is None


def _numpy_eval(
    pred: FastPredictor, cost: NmpcCost, q0, dq0, ref, u, Nc: int, jac: bool, q_ref=None
):
    """The numpy path: rollout on the held inputs, Jacobians mapped to u, then the cost
    (with the planned postures ``q_ref`` when given)."""
    Np = ref.shape[0]
    hold = np.minimum(np.arange(Np), Nc - 1)
    s, V = pred._check(q0, dq0, u.reshape(Nc, 4)[hold])
    if not jac:
        q, dq = pred._rollout_numpy(s, V)
        return cost.evaluate(q, dq, ref, q_ref=q_ref), q, dq
    q, dq, dQ, dD = pred._rollout_jac_numpy(s, V)
    M = np.zeros((Np, 4, Nc * 4))
    for l in range(Np):
        M[l, :, hold[l] * 4 : hold[l] * 4 + 4] = np.eye(4)
    dq_du = np.einsum("jilm,lmu->jiu", dQ, M)
    ddq_du = np.einsum("jilm,lmu->jiu", dD, M)
    return cost.evaluate(q, dq, ref, dq_du, ddq_du, q_ref=q_ref), q, dq


CASES = [
    {"obs": OBS, "hard_clearance": True, "qlim": True},
    {"obs": OBS, "hard_clearance": True, "qlim": False},
    {"obs": OBS, "hard_clearance": False, "qlim": True},
    {"obs": NO_OBS, "hard_clearance": True, "qlim": False},
    {"obs": NO_OBS, "hard_clearance": False, "qlim": True},
]


@pytest.mark.parametrize("case", range(len(CASES)))
@pytest.mark.parametrize("Np,Nc", HORIZONS)
def test_fused_evaluate_equals_numpy(rng: np.random.Generator, case: int, Np: int, Nc: int) -> None:
    c = CASES[case]
    kw = (
        {"q_min_deg": [-60.0, -20.0, -160.0, -140.0], "q_max_deg": [60.0, 130.0, 10.0, 70.0]}
        if c["qlim"]
        else {}
    )
    cfg = ControllerConfig(Np=Np, Nc=Nc, Q=1.0, R=0.3, hard_clearance=c["hard_clearance"], **kw)
    cost = NmpcCost(cfg, Arm(), c["obs"])
    variants = [
        (True, False, "paper", False),
        (False, False, "paper", False),
        (True, True, "paper", False),
        (True, False, "all_voltages", True),
        (True, True, "all_voltages", True),
    ]
    for inc, vel, inputs, linear in variants:
        pred = FastPredictor(
            _params(rng, increment=inc, velocity=vel, inputs=inputs, linear=linear)
        )
        fused = cost.fused(pred, Nc)
        assert fused is not None
        for _ in range(3):
            q0, dq0 = _state(rng)
            ref = np.array([0.5, -0.3, 0.5]) + rng.normal(0, 0.1, (Np, 3))
            u = rng.uniform(-24, 24, 4 * Nc)
            for jac in (False, True):
                ev, q, dq = fused(q0, dq0, ref, u, jac)
                ev0, q_0, dq_0 = _numpy_eval(pred, cost, q0, dq0, ref, u, Nc, jac)
                assert abs(ev.f - ev0.f) <= 1e-12 * abs(ev0.f)
                for a, b in [(q, q_0), (dq, dq_0), (ev.g, ev0.g), (ev.D_P, ev0.D_P)]:
                    assert _close(a, b)
                assert np.array_equal(np.isinf(ev.D_O), np.isinf(ev0.D_O))
                fin = np.isfinite(ev0.D_O)
                assert _close(ev.D_O[fin], ev0.D_O[fin])
                if jac:
                    for a, b in [(ev.grad, ev0.grad), (ev.hess, ev0.hess), (ev.jac_g, ev0.jac_g)]:
                        assert _close(a, b)
                else:
                    assert ev.grad is None and ev.hess is None and ev.jac_g is None


def test_fused_outputs_are_new_arrays_and_follow_new_weights(rng: np.random.Generator) -> None:
    cfg = ControllerConfig(Np=5, Nc=2)
    cost = NmpcCost(cfg, Arm(), OBS)
    pred = FastPredictor(_params(rng))
    fused = cost.fused(pred, 2)
    q0, dq0 = _state(rng)
    ref = np.tile([0.5, 0.0, 0.4], (5, 1))
    a, _, _ = fused(q0, dq0, ref, np.zeros(8), True)
    b, _, _ = fused(q0, dq0, ref, np.ones(8), True)
    assert (
        a.grad is not b.grad and a.hess is not b.hess and a.jac_g is not b.jac_g and a.g is not b.g
    )
    assert not np.array_equal(a.grad, b.grad)
    pred.set_params(_params(rng))  # the online learner swaps weights in place
    c, _, _ = fused(q0, dq0, ref, np.ones(8), True)
    c0, _, _ = _numpy_eval(pred, cost, q0, dq0, ref, np.ones(8), 2, True)
    assert _close(c.grad, c0.grad) and abs(c.f - c0.f) <= 1e-12 * abs(c0.f)


@pytest.mark.parametrize("solver", ["slsqp", "sqp"])
def test_nmpc_steps_match_the_numpy_path(rng: np.random.Generator, solver: str) -> None:
    Ts = 0.5
    cfg = ControllerConfig(
        Np=5,
        Nc=1,
        Q=1.0,
        R=0.02,
        hard_clearance=True,
        min_clearance=0.02,
        solver=solver,
        q_min_deg=[-60.0, -20.0, -160.0, -140.0],
        q_max_deg=[60.0, 130.0, 10.0, 70.0],
    )
    path = PolylinePath([(0.5, -0.3, 0.5), (0.5, 0.3, 0.5)], closed=False, lap_time_s=25.0)
    p = _params(rng)
    fast, ref = (
        NMPC(cfg, path, OBS, FastPredictor(p), Ts),
        NMPC(cfg, path, OBS, FastPredictor(p), Ts),
    )
    ref.use_kernels = False
    for k in range(5):
        q, dq = _state(rng)
        a, b = fast.step(k * Ts, q, dq), ref.step(k * Ts, q, dq)
        assert a.iterations == b.iterations and a.solver_status == b.solver_status
        assert np.allclose(a.V, b.V, rtol=0, atol=1e-9)
        assert abs(a.cost - b.cost) <= 1e-9 * abs(b.cost)


def _context_params(rng: np.random.Generator, k: int, shared: bool = False, **kw) -> NetParams:
    from dataclasses import replace

    p = _params(rng, Ts=0.1, **kw)
    U = rng.normal(0, 0.5, (4, p.weights[0].shape[1], k))
    A = rng.normal(0, 1.0, (4, k, k)) if shared else None  # the shared context's map
    return replace(p, context_weights=U, context=np.zeros((4, k)), context_map=A)


RECURSIVE_CASES = [
    ("context", {"k": 1, "velocity": True, "inputs": "all_voltages"}, {"context_residual": True}),
    ("context", {"k": 2, "velocity": True, "inputs": "all_voltages"}, {"context_iterations": 3}),
    ("context", {"k": 1, "velocity": False, "inputs": "paper"}, {"context_residual": True}),
    (
        "context",
        {"k": 1, "velocity": True, "inputs": "all_voltages", "shared": True},
        {"context_shared": True, "context_residual": True},
    ),
    (
        "context",
        {"k": 2, "velocity": False, "inputs": "paper", "shared": True},
        {"context_shared": True},
    ),
    (
        "context",
        {"k": 1, "velocity": True, "inputs": "all_voltages", "shared": True},
        {"context_shared": True, "context_residual": True, "context_iterations": 4},
    ),
    (
        "context",
        {"k": 2, "velocity": False, "inputs": "paper", "shared": True},
        {"context_shared": True, "context_iterations": 3},
    ),
    ("rls", {"velocity": True, "inputs": "paper"}, {}),
    ("rls", {"velocity": False, "inputs": "all_voltages"}, {"forgetting": 0.95}),
]


@pytest.mark.parametrize("method,net,online", RECURSIVE_CASES)
def test_compiled_recursive_update_equals_numpy(
    rng: np.random.Generator, method: str, net: dict, online: dict
) -> None:
    """The compiled learner step (context filter per net or shared, its RLS residual, plain
    RLS) follows the numpy rules to rounding over 300 samples with an abrupt change halfway."""
    from nmpc.controller.learner import OnlineLearner
    from nmpc.workflows.schema import OnlineConfig

    net = dict(net)
    k = net.pop("k", 0)
    p = _context_params(rng, k, **net) if k else _params(rng, Ts=0.1, **net)
    if online.get("context_shared"):
        assert p.context_map is not None
    cfg = OnlineConfig(method=method, window=20, change_factor=4.0, **online)
    fast, ref = OnlineLearner(p, cfg), OnlineLearner(p, cfg)
    assert fast._use_kernel
    ref._use_kernel = False
    q = rng.normal(0, 0.3, (300, 4))
    V = rng.normal(0, 3.0, (300, 4))
    dq = rng.normal(0, 0.5, (300, 4))
    if k:  # a plant of the family: the nets at a hidden context that jumps halfway
        zs = [rng.normal(0, 0.7, (4, k)), rng.normal(0, 0.7, (4, k))]
        plants = [FastPredictor(p.with_context(z)) for z in zs]
        nxt = [plants[j >= 150].step(q[j], dq[j], V[j]) for j in range(300)]
        q_next = np.array([a[0][0] for a in nxt]) + np.where(np.arange(300)[:, None] >= 150, 0.3, 0)
        dq_next = np.array([a[1][0] for a in nxt])
    else:
        step = 0.02 * np.tanh(V + q) + np.where(np.arange(300)[:, None] >= 150, 0.5, 0.0)
        q_next, dq_next = q + step, dq + step
    for j in range(300):
        a = fast.update(q[j], dq[j], V[j], q_next[j], dq_next[j])
        b = ref.update(q[j], dq[j], V[j], q_next[j], dq_next[j])
        assert a["change"] == b["change"] and a["accepted"] == b["accepted"], j
        assert abs(a["loss_after"] - b["loss_after"]) <= 1e-7 * max(1.0, abs(b["loss_after"]))
    assert fast.n_changes == ref.n_changes >= 1
    pa, pb = fast.params, ref.params
    assert _close(pa.flat(), pb.flat(), 1e-10)
    assert (pa.linear is None) == (pb.linear is None)
    if pb.linear is not None:
        assert _close(pa.linear, pb.linear, 1e-10)
    if k:
        assert _close(pa.context, pb.context, 1e-10)
        assert np.abs(pa.context).max() > 1e-3  # the filter moved
    for stage in ref._Ps:
        assert _close(fast._Ps[stage], ref._Ps[stage], 1e-10)
    V5 = rng.normal(0, 3.0, (5, 4))
    assert _close(
        fast.predictor.rollout(q[0], dq[0], V5)[0], ref.predictor.rollout(q[0], dq[0], V5)[0]
    )


def test_fused_follows_the_joint_tube(rng: np.random.Generator) -> None:
    """A tightening set after the compiled evaluation was built reaches its bound rows."""
    lo, hi = [-60.0, -20.0, -160.0, -140.0], [60.0, 130.0, 10.0, 70.0]
    cfg = ControllerConfig(Np=5, Nc=2, q_min_deg=lo, q_max_deg=hi)
    cost = NmpcCost(cfg, Arm(), OBS)
    pred = FastPredictor(_params(rng))
    fused = cost.fused(pred, 2)
    q0, dq0 = _state(rng)
    ref = np.tile([0.5, 0.0, 0.4], (5, 1))
    u = rng.uniform(-6, 6, 8)
    before, q, _ = fused(q0, dq0, ref, u, False)
    m = np.radians([1.0, 2.0, 0.0, 3.0])
    cost.set_joint_margin(m)
    after, _, _ = fused(q0, dq0, ref, u, False)
    ref_eval, _, _ = _numpy_eval(pred, cost, q0, dq0, ref, u, 2, False)
    assert _close(after.g, ref_eval.g)
    rows = after.g[-40:]
    assert np.allclose(rows[:20], (np.radians(hi) - m - q).ravel())
    assert np.allclose(rows[20:], (q - np.radians(lo) - m).ravel())
    assert np.allclose(after.g[-40:] - before.g[-40:], -np.tile(m, 10))


def test_fused_evaluation_reads_the_velocity_margin(rng: np.random.Generator) -> None:
    """The velocity tube's margin reaches the compiled constants in place: the velocity rows
    of g drop by the margin, as in the numpy evaluation."""
    cfg = ControllerConfig(Np=5, Nc=2)
    cost = NmpcCost(cfg, Arm(), OBS)
    pred = FastPredictor(_params(rng))
    fused = cost.fused(pred, 2)
    assert fused is not None
    q0, dq0 = _state(rng)
    ref = np.tile([0.5, 0.0, 0.4], (5, 1))
    u = rng.uniform(-5, 5, 8)
    a, q, dq = fused(q0, dq0, ref, u, False)
    cost.set_velocity_margin(0.3)
    b, _, _ = fused(q0, dq0, ref, u, False)
    nv = 4 * 5
    np.testing.assert_allclose(b.g[: 2 * nv], a.g[: 2 * nv] - 0.3, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(b.g[2 * nv :], a.g[2 * nv :])
    np.testing.assert_allclose(cost.evaluate(q, dq, ref).g, b.g, rtol=0, atol=1e-12)
    cost.set_velocity_margin(1e9)  # capped at half the bound
    assert cost.velocity_margin == pytest.approx(0.5 * np.radians(cfg.dq_max_deg_s))
    with pytest.raises(NmpcError, match="velocity margin"):
        cost.set_velocity_margin(-1.0)
