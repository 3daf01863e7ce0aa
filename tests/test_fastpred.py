"""The numpy fast path against the torch model (values and autograd Jacobians)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from nmpc import NmpcError
from nmpc.controller.fastpred import FastPredictor
from nmpc.controller.model import NeuralModel
from nmpc.workflows.schema import ModelConfig

torch.set_num_threads(1)

CONFIGS = [
    ModelConfig(),
    ModelConfig(increment_target=False),
    ModelConfig(predict_velocity=True),
    ModelConfig(predict_velocity=True, increment_target=False),
    ModelConfig(hidden=(7, 5)),
    ModelConfig(inputs="all_voltages"),
    ModelConfig(inputs="all_voltages", predict_velocity=True),
    ModelConfig(inputs="all_voltages", predict_velocity=True, increment_target=False),
    ModelConfig(inputs="all_voltages", hidden=(6, 5)),
]


def _random_model(cfg: ModelConfig, seed: int, Ts: float = 0.5) -> NeuralModel:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    no = 2 if cfg.predict_velocity else 1
    ni = 12 if cfg.inputs == "all_voltages" else 9
    m = NeuralModel(
        cfg,
        Ts,
        rng.normal(size=(4, ni)) * 0.3,
        rng.uniform(0.5, 2.0, (4, ni)),
        rng.normal(size=(4, no)) * 0.01,
        rng.uniform(0.01, 0.1, (4, no)),
    )
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.7)
    return m


def _inputs(rng: np.random.Generator, n_pred: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return rng.normal(size=4) * 0.8, rng.normal(size=4) * 2.0, rng.uniform(-24, 24, (n_pred, 4))


@pytest.mark.parametrize("ci", range(len(CONFIGS)))
def test_step_and_rollout_match_torch(ci: int, rng: np.random.Generator) -> None:
    cfg = CONFIGS[ci]
    m = _random_model(cfg, 10 + ci)
    fp = m.predictor()
    # batched one step
    q, dq, V = rng.normal(size=(50, 4)), rng.normal(size=(50, 4)), rng.uniform(-24, 24, (50, 4))
    with torch.no_grad():
        tq, tdq = m(torch.as_tensor(q), torch.as_tensor(dq), torch.as_tensor(V))
    fq, fdq = fp.step(q, dq, V)
    np.testing.assert_allclose(fq, tq.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fdq, tdq.numpy(), rtol=0, atol=1e-12)
    pq, pdq = fp.params.predict(q, dq, V)
    np.testing.assert_allclose(pq, tq.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(pdq, tdq.numpy(), rtol=0, atol=1e-12)
    # recursive rollout
    q0, dq0, Vs = _inputs(rng, 6)
    with torch.no_grad():
        rq, rdq = m.rollout(
            torch.as_tensor(q0[None]), torch.as_tensor(dq0[None]), torch.as_tensor(Vs[None])
        )
    oq, odq = fp.rollout(q0, dq0, Vs)
    np.testing.assert_allclose(oq, rq[0].numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(odq, rdq[0].numpy(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("ci", range(len(CONFIGS)))
def test_jacobians_match_autograd(ci: int, rng: np.random.Generator) -> None:
    cfg = CONFIGS[ci]
    m = _random_model(cfg, 20 + ci)
    fp = m.predictor()
    q0, dq0, Vs = _inputs(rng, 5)

    def f(V: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        q, dq = m.rollout(x0[None, :4], x0[None, 4:], V[None])
        return torch.cat([q[0], dq[0]], dim=1)  # (Np, 8)

    x0 = torch.as_tensor(np.concatenate([q0, dq0]))
    JV, Jx = torch.autograd.functional.jacobian(f, (torch.as_tensor(Vs), x0))
    out = fp.rollout_jac(q0, dq0, Vs, with_state=True)
    q, dq, dq_dV, ddq_dV, dq_dx0, ddq_dx0 = out
    np.testing.assert_allclose(
        q, f(torch.as_tensor(Vs), x0).detach().numpy()[:, :4], atol=1e-12, rtol=0
    )
    np.testing.assert_allclose(dq_dV, JV[:, :4].numpy(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(ddq_dV, JV[:, 4:].numpy(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(dq_dx0, Jx[:, :4].numpy(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(ddq_dx0, Jx[:, 4:].numpy(), atol=1e-9, rtol=0)
    # the protocol's 4-tuple gives the same as rollout()
    q4, dq4, a, b = fp.rollout_jac(q0, dq0, Vs)
    rq, rdq = fp.rollout(q0, dq0, Vs)
    np.testing.assert_array_equal(q4, rq)
    np.testing.assert_allclose(dq4, rdq, atol=1e-12, rtol=0)
    assert a.shape == (5, 4, 5, 4) and b.shape == (5, 4, 5, 4)
    # causality: step j does not depend on later inputs
    for j in range(5):
        assert np.all(dq_dV[j, :, j + 1 :] == 0.0)


@pytest.mark.parametrize("ci", [0, 2, 4, 5, 6])
def test_parameter_jacobian_matches_autograd(ci: int, rng: np.random.Generator) -> None:
    cfg = CONFIGS[ci]
    m = _random_model(cfg, 30 + ci)
    p = m.params()
    q, dq, V = rng.normal(size=(7, 4)), rng.normal(size=(7, 4)), rng.uniform(-24, 24, (7, 4))
    x = p.inputs(q, dq, V)
    y, J = p.jacobian(x)
    np.testing.assert_allclose(y, p.forward(x), atol=1e-13, rtol=0)
    for i, net in enumerate(m.nets):
        params = dict(net.named_parameters())
        xi = torch.as_tensor(x[i])

        def g(*flat: torch.Tensor) -> torch.Tensor:
            return torch.func.functional_call(net, dict(zip(params, flat, strict=True)), (xi,))

        Jt = torch.autograd.functional.jacobian(g, tuple(params.values()))
        Jt = torch.cat([j.reshape(7, p.n_out, -1) for j in Jt], dim=-1).numpy()
        np.testing.assert_allclose(J[i], Jt, atol=1e-10, rtol=0)
    # flat/with_flat round trip
    theta = p.flat()
    assert theta.shape == (4, p.n_params)
    np.testing.assert_array_equal(p.with_flat(theta).flat(), theta)


def test_bad_shapes_are_refused() -> None:
    fp = _random_model(ModelConfig(), 0).predictor()
    with pytest.raises(NmpcError, match="shape"):
        fp.rollout(np.zeros(4), np.zeros(4), np.zeros((5, 3)))


def _fd_jacobian(fp, q0, dq0, Vs, h=1e-6):
    """Central finite differences of the rollout w.r.t. every input V[l, m]."""
    npred = Vs.shape[0]
    Jq, Jd = np.zeros((npred, 4, npred, 4)), np.zeros((npred, 4, npred, 4))
    for ll in range(npred):
        for mm in range(4):
            Vp, Vm = Vs.copy(), Vs.copy()
            Vp[ll, mm] += h
            Vm[ll, mm] -= h
            (qp, dp), (qm, dm) = fp.rollout(q0, dq0, Vp), fp.rollout(q0, dq0, Vm)
            Jq[:, :, ll, mm] = (qp - qm) / (2 * h)
            Jd[:, :, ll, mm] = (dp - dm) / (2 * h)
    return Jq, Jd


@pytest.mark.parametrize("velocity", [False, True])
def test_all_voltages_couple_the_joints_and_jacobians_match_finite_differences(
    velocity: bool, rng: np.random.Generator
) -> None:
    cfg = ModelConfig(inputs="all_voltages", predict_velocity=velocity)
    fp = _random_model(cfg, 40 + velocity, Ts=0.1).predictor()
    q0, dq0, Vs = _inputs(rng, 4)
    _, _, dq_dV, ddq_dV = fp.rollout_jac(q0, dq0, Vs)
    Jq, Jd = _fd_jacobian(fp, q0, dq0, Vs)
    np.testing.assert_allclose(dq_dV, Jq, atol=1e-7, rtol=1e-6)
    np.testing.assert_allclose(ddq_dV, Jd, atol=1e-6, rtol=1e-6)
    # the first step of joint i depends on every voltage, not only V_i
    cross = np.abs(dq_dV[0, :, 0, :])[~np.eye(4, dtype=bool)]
    assert cross.min() > 1e-9  # (random nets saturate: small, but not zero)
    # the paper's layout: the first step of joint i sees V_i only
    fpp = _random_model(ModelConfig(predict_velocity=velocity), 42, Ts=0.1).predictor()
    _, _, jp, _ = fpp.rollout_jac(q0, dq0, Vs)
    np.testing.assert_array_equal(jp[0, :, 0, :][~np.eye(4, dtype=bool)], 0.0)


@pytest.mark.parametrize("ci", [0, 2, 5, 6])
def test_linear_term_is_folded_into_the_fast_path(ci: int, rng: np.random.Generator) -> None:
    cfg = CONFIGS[ci]
    m = _random_model(cfg, 50 + ci, Ts=0.1)
    p0 = m.params()
    c = rng.normal(0, 0.3, (4, p0.n_out, p0.n_in))
    p = replace(p0, linear=c)
    fp = FastPredictor(p)
    q, dq, V = rng.normal(size=(20, 4)), rng.normal(size=(20, 4)), rng.uniform(-24, 24, (20, 4))
    # oracle: the nets' normalised outputs plus c x, by hand from the torch model
    with torch.no_grad():
        x = m.inputs(torch.as_tensor(q), torch.as_tensor(dq), torch.as_tensor(V))
        yn = m.forward_norm(x).numpy() + np.einsum("iok,nik->nio", c, x.numpy())
    y = yn * p0.y_std + p0.y_mean
    qn_ref = y[..., 0] + q
    fq, fdq = fp.step(q, dq, V)
    np.testing.assert_allclose(fq, qn_ref, atol=1e-12, rtol=0)
    if cfg.predict_velocity:
        np.testing.assert_allclose(fdq, y[..., 1] + dq, atol=1e-12, rtol=0)
    pq, pdq = p.predict(q, dq, V)
    np.testing.assert_allclose(pq, fq, atol=1e-12, rtol=0)
    np.testing.assert_allclose(pdq, fdq, atol=1e-12, rtol=0)
    # rollout = repeated steps; Jacobians = finite differences
    q0, dq0, Vs = _inputs(rng, 4)
    rq, rdq = fp.rollout(q0, dq0, Vs)
    sq, sdq = q0[None], dq0[None]
    for j in range(4):
        sq, sdq = fp.step(sq, sdq, Vs[j : j + 1])
        np.testing.assert_allclose(rq[j], sq[0], atol=1e-12, rtol=0)
        np.testing.assert_allclose(rdq[j], sdq[0], atol=1e-10, rtol=0)
    _, _, dq_dV, ddq_dV = fp.rollout_jac(q0, dq0, Vs)
    Jq, Jd = _fd_jacobian(fp, q0, dq0, Vs)
    np.testing.assert_allclose(dq_dV, Jq, atol=1e-7, rtol=1e-6)
    np.testing.assert_allclose(ddq_dV, Jd, atol=1e-6, rtol=1e-6)
    with pytest.raises(NmpcError, match="linear term"):
        FastPredictor(replace(p0, linear=np.zeros((4, 3, 2))))
