"""Cost eq. 10 and constraints: values against a direct transcription of the
formula, gradients against finite differences through a predictor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc.controller.cost import NmpcCost
from nmpc.controller.geometry import Arm, Spheres, clearances, end_effector
from nmpc.controller.predictors import LinearToyPredictor
from nmpc.workflows.schema import ControllerConfig

OBS = Spheres(
    np.array([[0.35, -0.1, 0.6], [0.5, 0.2, 0.2], [0.1, 0.3, 0.5]]), np.array([0.08, 0.06, 0.07])
)


def _setup(Np: int, Nc: int, rng: np.random.Generator, **kw):
    cfg = ControllerConfig(Np=Np, Nc=Nc, Q=1.0, R=0.3, **kw)
    cost = NmpcCost(cfg, Arm(), OBS)
    pred = LinearToyPredictor(0.1, gain=rng.uniform(0.2, 0.4, 4), tau=rng.uniform(0.02, 0.1, 4))
    q0 = np.radians([-10.0, 50.0, -70.0, -40.0]) + rng.normal(0, 0.1, 4)
    dq0 = rng.normal(0, 0.3, 4)
    ref = np.array([0.5, -0.3, 0.5]) + rng.normal(0, 0.05, (Np, 3))
    hold = np.minimum(np.arange(Np), Nc - 1)

    def f(u: np.ndarray, jac: bool = False):
        V = u.reshape(Nc, 4)[hold]
        if not jac:
            q, dq = pred.rollout(q0, dq0, V)
            return cost.evaluate(q, dq, ref), q, dq
        q, dq, dQ, dD = pred.rollout_jac(q0, dq0, V)
        # chain rule over held steps, written independently of the NMPC's mapping
        M = np.zeros((Np, 4, Nc * 4))
        for l in range(Np):
            M[l, :, hold[l] * 4 : hold[l] * 4 + 4] = np.eye(4)
        dq_du = np.einsum("jilm,lmu->jiu", dQ, M)
        ddq_du = np.einsum("jilm,lmu->jiu", dD, M)
        return cost.evaluate(q, dq, ref, dq_du, ddq_du), q, dq

    return cfg, cost, f, ref


def test_value_matches_eq10(rng: np.random.Generator) -> None:
    cfg, cost, f, ref = _setup(5, 1, rng, smooth_delta=0.0, softmin_sharpness=1e6)
    u = rng.uniform(-5, 5, 4)
    ev, q, dq = f(u)
    total = 0.0
    for j in range(5):
        DP = float(np.linalg.norm(end_effector(q[j]) - ref[j]))
        DO = float(clearances(q[j], OBS, Arm()).min())
        assert ev.D_P[j] == pytest.approx(DP, abs=1e-12)
        assert ev.D_O[j] == pytest.approx(DO, abs=1e-12)
        total += cfg.Q * (math.exp(DP) - 1.0) / (math.exp(2.4) - 1.0)
        total += cfg.R * (math.exp(-DO) - math.exp(-1.2)) / (1.0 - math.exp(-1.2))
    assert ev.f == pytest.approx(total, rel=1e-5)  # soft-min bias <= log(15)/1e6 m
    dq_max = math.radians(cfg.dq_max_deg_s)
    assert np.allclose(ev.g[:20], dq_max - dq.ravel()) and np.allclose(
        ev.g[20:40], dq_max + dq.ravel()
    )
    d = clearances(q, OBS, Arm())
    assert np.allclose(ev.g[40:], d.ravel() - cfg.min_clearance)
    assert ev.g.size == cost.n_constraints(5)


def test_softmin_is_below_the_true_min_by_at_most_log_n_over_kappa(
    rng: np.random.Generator,
) -> None:
    _, cost, f, _ = _setup(5, 1, rng, softmin_sharpness=50.0)
    ev, q, _ = f(rng.uniform(-5, 5, 4))
    sm = -np.log(np.exp(-50.0 * clearances(q, OBS, Arm()).reshape(5, -1)).sum(axis=1)) / 50.0
    assert np.all(sm <= ev.D_O + 1e-12) and np.all(ev.D_O - sm <= math.log(9) / 50.0 + 1e-12)


@pytest.mark.parametrize("Np,Nc", [(5, 1), (6, 3), (4, 4)])
def test_gradients_vs_finite_differences(Np: int, Nc: int, rng: np.random.Generator) -> None:
    _, _, f, _ = _setup(Np, Nc, rng, smooth_delta=1e-3, softmin_sharpness=100.0)
    u = rng.uniform(-6, 6, 4 * Nc)
    ev, _, _ = f(u, jac=True)
    h = 1e-6
    fd_f = np.zeros_like(u)
    fd_g = np.zeros((ev.g.size, u.size))
    for i in range(u.size):
        e = np.zeros_like(u)
        e[i] = h
        ep, em = f(u + e)[0], f(u - e)[0]
        fd_f[i] = (ep.f - em.f) / (2 * h)
        fd_g[:, i] = (ep.g - em.g) / (2 * h)
    assert np.allclose(ev.grad, fd_f, rtol=1e-5, atol=1e-9)
    assert np.allclose(ev.jac_g, fd_g, rtol=1e-5, atol=1e-8)
    # the Gauss-Newton Hessian is symmetric positive semidefinite
    assert np.allclose(ev.hess, ev.hess.T)
    assert np.linalg.eigvalsh(ev.hess).min() >= -1e-12 * np.abs(ev.hess).max()


def test_no_obstacles_and_soft_clearance(rng: np.random.Generator) -> None:
    cfg = ControllerConfig(Np=3, Nc=1, hard_clearance=False)
    cost = NmpcCost(cfg, Arm(), OBS)
    assert cost.n_constraints(3) == 24
    empty = NmpcCost(cfg, Arm(), Spheres(np.zeros((0, 3)), np.zeros(0)))
    q = np.tile(np.radians([0.0, 50, -70, -40]), (3, 1))
    ev = empty.evaluate(q, np.zeros((3, 4)), end_effector(q))
    assert np.all(np.isinf(ev.D_O))
    # only the constant obstacle offset -R e^{-DOmax}/(1 - e^{-DOmax}) per step remains (+ delta term)
    const = -3 * cfg.R * math.exp(-1.2) / (1 - math.exp(-1.2))
    assert ev.f == pytest.approx(
        const + 3 * (math.exp(cfg.smooth_delta) - 1) / (math.exp(2.4) - 1), abs=1e-12
    )
