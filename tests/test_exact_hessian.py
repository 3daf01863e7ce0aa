"""The exact Hessian of the NMPC cost (``[controller] sqp_hessian = "exact"``): the outer
curvature through the rollout plus the nets' own, by an adjoint pass. Oracle: central
differences of the analytic gradient (itself checked against differences of the cost in
``tests/test_cost.py``); then the numpy twin against the compiled kernel, and the SQP on it
against the Gauss-Newton SQP."""

from __future__ import annotations

import numpy as np
import pytest
from _nets import random_params

from nmpc import NmpcError
from nmpc.controller import fastpred
from nmpc.controller import solver as slv
from nmpc.controller.cost import NmpcCost
from nmpc.controller.fastpred import FastPredictor, NetParams
from nmpc.controller.geometry import Arm, Spheres
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.workflows.schema import ControllerConfig, builtin_workflow

needs_kernels = pytest.mark.skipif(
    fastpred._kernels() is None, reason="numba not installed or switched off"
)

OBS = Spheres(
    np.array([[0.35, -0.1, 0.6], [0.5, 0.2, 0.2], [0.1, 0.3, 0.5]]), np.array([0.08, 0.06, 0.07])
)
# (increment, predict_velocity, inputs, linear term): the paper's nets, and ours
VARIANTS = [
    (True, False, "paper", False),
    (True, True, "all_voltages", True),
    (False, True, "paper", False),
]


def _params(rng, increment, velocity, inputs, linear, hidden=(10,), Ts=0.1) -> NetParams:
    return random_params(
        rng, hidden=hidden, increment=increment, velocity=velocity, Ts=Ts, inputs=inputs,
        linear=linear,
    )  # fmt: skip


def _cfg(Np: int, Nc: int, hessian: str) -> ControllerConfig:
    return ControllerConfig(
        Np=Np,
        Nc=Nc,
        Q=1.0,
        R=0.3,
        hard_clearance=True,
        posture_weight=0.2,
        q_min_deg=[-60.0, -20.0, -160.0, -140.0],
        q_max_deg=[60.0, 130.0, 10.0, 70.0],
        sqp_hessian=hessian,
    )


def _problem(rng, Np: int):
    q0 = np.radians([-10.0, 50.0, -70.0, -40.0]) + rng.normal(0, 0.2, 4)
    dq0 = rng.normal(0, 0.3, 4)
    ref = np.tile([0.5, 0.0, 0.4], (Np, 1)) + rng.normal(0, 0.05, (Np, 3))
    q_ref = q0 + rng.normal(0, 0.1, (Np, 4))
    return q0, dq0, ref, q_ref


def _fd_hessian(grad, u: np.ndarray, h: float = 1e-6) -> np.ndarray:
    H = np.empty((u.size, u.size))
    for i in range(u.size):
        e = np.zeros(u.size)
        e[i] = h
        H[:, i] = (grad(u + e) - grad(u - e)) / (2.0 * h)
    return 0.5 * (H + H.T)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@needs_kernels
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize(("Np", "Nc"), [(1, 1), (5, 2), (5, 5), (8, 3)])
def test_exact_hessian_is_the_cost_s_second_derivative(
    rng: np.random.Generator, variant, Np: int, Nc: int
) -> None:
    pred = FastPredictor(_params(rng, *variant))
    exact = NmpcCost(_cfg(Np, Nc, "exact"), Arm(), OBS).fused(pred, Nc)
    gn = NmpcCost(_cfg(Np, Nc, "gauss_newton"), Arm(), OBS).fused(pred, Nc)
    assert exact is not None and gn is not None
    worse = 0
    for _ in range(3):
        q0, dq0, ref, q_ref = _problem(rng, Np)
        u = rng.uniform(-8.0, 8.0, 4 * Nc)
        ev = exact(q0, dq0, ref, u, True, q_ref)[0]
        ev_gn = gn(q0, dq0, ref, u, True, q_ref)[0]

        def grad(v, q0=q0, dq0=dq0, ref=ref, q_ref=q_ref):
            return gn(q0, dq0, ref, v, True, q_ref)[0].grad

        H_fd = _fd_hessian(grad, u)
        assert ev.hess is not None and ev_gn.hess is not None
        np.testing.assert_allclose(ev.grad, ev_gn.grad, rtol=0, atol=0)  # only the Hessian moves
        assert _rel(ev.hess, H_fd) < 1e-6
        worse += _rel(ev_gn.hess, H_fd) > 1e-3  # the Gauss-Newton model is not it
    assert worse >= 2


@needs_kernels
@pytest.mark.parametrize("variant", VARIANTS)
def test_numpy_exact_hessian_is_the_compiled_one(rng: np.random.Generator, variant) -> None:
    Np, Nc = 6, 3
    pred = FastPredictor(_params(rng, *variant))
    cost = NmpcCost(_cfg(Np, Nc, "exact"), Arm(), OBS)
    fused = cost.fused(pred, Nc)
    assert fused is not None
    hold = np.minimum(np.arange(Np), Nc - 1)
    for _ in range(3):
        q0, dq0, ref, q_ref = _problem(rng, Np)
        u = rng.uniform(-8.0, 8.0, 4 * Nc)
        V = u.reshape(Nc, 4)[hold]
        q, _, dQ, _ = pred.rollout_jac(q0, dq0, V)
        dQu = np.zeros((Np, 4, 4 * Nc))
        for j, l in enumerate(hold):
            dQu[:, :, 4 * l : 4 * l + 4] += dQ[:, :, j]
        H = cost.exact_hessian(pred, q0, dq0, V, q, dQu, ref, hold, q_ref)
        ev = fused(q0, dq0, ref, u, True, q_ref)[0]
        assert ev.hess is not None
        assert _rel(H, ev.hess) < 1e-6  # the twin's outer curvature by differences


def test_rollout_curvature_needs_one_hidden_layer(rng: np.random.Generator) -> None:
    pred = FastPredictor(_params(rng, True, False, "paper", False, hidden=(6, 6)))
    with pytest.raises(NmpcError, match="one-hidden-layer"):
        pred.rollout_curvature(np.zeros(4), np.zeros(4), np.zeros((3, 4)), np.zeros((3, 4)))


@needs_kernels
def test_sqp_on_the_exact_hessian_reaches_the_same_optima_in_fewer_iterations() -> None:
    """The paper task at (Np, Nc) = (5, 5), the horizon where the Gauss-Newton model needs
    the most iterations, along a closed loop on the model (each step warm-started from the
    last solution shifted, as the controller does): from the same starts the SQP on the
    exact Hessian (no secant correction) ends at the Gauss-Newton SQP's optimum, in fewer
    iterations in total; the compiled SQP makes the Python one's decisions."""
    wf = builtin_workflow("paper")
    path = PolylinePath.from_config(wf.path)
    rng = np.random.default_rng(3)
    pred = FastPredictor(_params(rng, True, False, "paper", False, Ts=wf.Ts))
    Np, Nc = 5, 5
    ctrls = {}
    for hessian in ("gauss_newton", "exact"):
        cfg = wf.controller.model_copy(
            update={"solver": "sqp", "Np": Np, "Nc": Nc, "sqp_hessian": hessian}
        )
        ctrls[hessian] = NMPC(cfg, path, wf.obstacles, pred, wf.Ts)
    lb, ub = ctrls["exact"].lb, ctrls["exact"].ub
    solve = slv.compiled_sqp(ctrls["exact"].cost, pred, Nc)
    assert solve is not None
    q, dq = np.radians(wf.simulate.q0_deg), np.zeros(4)
    u_prev = np.zeros(4 * Nc)
    its = {"gauss_newton": 0, "exact": 0}
    same = both = 0
    for k in range(12):
        ref = np.asarray(path.reference(k * wf.Ts + wf.Ts * np.arange(1, Np + 1)))
        u0 = np.clip(np.r_[u_prev[4:], u_prev[-4:]], lb, ub)
        res = {}
        for hessian, ctrl in ctrls.items():
            fused = ctrl.cost.fused(pred, Nc)
            assert fused is not None

            def ev(u, jac, fused=fused, q=q, dq=dq, ref=ref):
                return fused(q, dq, ref, u, jac)[0]

            r = res[hessian] = slv.solve_sqp(
                ev, u0, lb, ub, max_iter=100, kkt_tol=1e-6, secant=hessian != "exact"
            )
            its[hessian] += r.iterations
        c, _, _ = solve(q, dq, ref, u0, lb, ub, max_iter=100, kkt_tol=1e-6)
        assert c.f == pytest.approx(res["exact"].f, rel=1e-8)
        a, b = res["gauss_newton"], res["exact"]
        if a.converged and b.converged:
            both += 1
            same += abs(a.f - b.f) <= 1e-6 * abs(a.f)
        u_prev = a.u
        qn, dqn = pred.rollout(q, dq, a.u[:4][None])
        q, dq = qn[0], dqn[0]
    assert both >= 8 and same >= both - 1, (both, same)
    assert its["exact"] < 0.8 * its["gauss_newton"], its


def test_numpy_controller_uses_the_exact_hessian(rng: np.random.Generator) -> None:
    """Without the compiled kernels the controller's evaluation carries the exact Hessian
    too, and its SQP runs without the secant correction."""
    wf = builtin_workflow("paper")
    path = PolylinePath.from_config(wf.path)
    pred = FastPredictor(_params(rng, True, False, "paper", False, Ts=wf.Ts))
    cfg = wf.controller.model_copy(
        update={"solver": "sqp", "Np": 5, "Nc": 2, "sqp_hessian": "exact"}
    )
    seen = []

    ctrl = NMPC(cfg, path, wf.obstacles, pred, wf.Ts)
    ctrl.use_kernels = False
    orig = ctrl.cost.exact_hessian

    def spy(*a, **k):
        seen.append(1)
        return orig(*a, **k)

    ctrl.cost.exact_hessian = spy  # type: ignore[method-assign]
    q = np.radians(wf.simulate.q0_deg)
    out = ctrl.step(0.0, q, np.zeros(4))
    assert seen and np.isfinite(out.V).all()
    assert ctrl._exact_hessian()
    gn = NMPC(
        cfg.model_copy(update={"sqp_hessian": "gauss_newton"}), path, wf.obstacles, pred, wf.Ts
    )
    assert not gn._exact_hessian()


def test_convexify_reflects_negative_curvature(rng: np.random.Generator) -> None:
    """For an exact (indefinite) Hessian the QP takes the eigenvalues' magnitudes, floored;
    the default only floors them (the Gauss-Newton model is positive semidefinite)."""
    V = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    B = (V * np.array([-2.0, 1e-12, 3.0])) @ V.T
    for reflect, want in ((True, [2.0, 3e-8, 3.0]), (False, [3e-8, 3e-8, 3.0])):
        T, G = slv._convexify(B, 1e-8, reflect=reflect)
        np.testing.assert_allclose(np.linalg.eigvalsh(G), sorted(want), rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(T.T @ G @ T, np.eye(3), atol=1e-6)
