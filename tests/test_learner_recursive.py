"""The recursive online rules (``[online] method = "rls" | "ekf"``) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc import NmpcError
from nmpc.controller.fastpred import NetParams
from nmpc.controller.learner import OnlineLearner, ekf_step, rls_step
from nmpc.workflows.schema import OnlineConfig


def _net(
    rng: np.random.Generator, hidden=(6,), layout="paper", velocity=False, fitted=False
) -> NetParams:
    """Random nets; ``fitted``: input statistics that normalise :func:`_samples` (as after
    training), else arbitrary ones."""
    no = 2 if velocity else 1
    ni = 12 if layout == "all_voltages" else 9
    nv = ni - 8
    x_std = np.tile([14.0] * nv + [0.8] * 4 + [1.5] * 4, (4, 1))
    sizes = (ni, *hidden, no)
    ws = tuple(rng.normal(0, 0.5, (4, o, i)) for i, o in zip(sizes[:-1], sizes[1:], strict=True))
    bs = tuple(rng.normal(0, 0.1, (4, o)) for o in sizes[1:])
    return NetParams(
        weights=ws,
        biases=bs,
        x_mean=np.zeros((4, ni)) if fitted else rng.normal(0, 0.1, (4, ni)),
        x_std=x_std if fitted else rng.uniform(0.5, 3.0, (4, ni)),
        y_mean=rng.normal(0, 0.01, (4, no)),
        y_std=rng.uniform(0.01, 0.1, (4, no)),
        Ts=0.1,
        increment=True,
        predict_velocity=velocity,
        layout=layout,
    )


def _samples(rng: np.random.Generator, n: int):
    return rng.normal(0, 0.8, (n, 4)), rng.normal(0, 1.5, (n, 4)), rng.uniform(-24, 24, (n, 4))


def _weighted_ls(Phi, T, theta0, p0, lam):
    """argmin sum_k lam^(n-1-k) |t_k - theta phi_k|^2 + lam^n |theta - theta0|^2 / p0."""
    n, m = Phi.shape
    w = lam ** np.arange(n - 1, -1, -1)
    A = (Phi * w[:, None]).T @ Phi + lam**n / p0 * np.eye(m)
    b = (Phi * w[:, None]).T @ T + lam**n / p0 * theta0.T
    return np.linalg.solve(A, b).T, np.linalg.inv(A)


@pytest.mark.parametrize("lam", [1.0, 0.97])
def test_rls_step_equals_the_weighted_least_squares_solution(
    lam: float, rng: np.random.Generator
) -> None:
    n, m, O, p0 = 80, 7, 2, 5.0
    Phi = rng.normal(size=(n, m))
    T = Phi @ rng.normal(size=(m, O)) + 0.1 * rng.normal(size=(n, O))
    theta0 = rng.normal(size=(O, m))
    theta, P = theta0[None].copy(), p0 * np.eye(m)[None]
    for k in range(n):
        theta, P = rls_step(theta, P, Phi[k][None], T[k][None], lam)
    ref, P_ref = _weighted_ls(Phi, T, theta0, p0, lam)
    np.testing.assert_allclose(theta[0], ref, atol=1e-9, rtol=0)
    np.testing.assert_allclose(P[0], P_ref, atol=1e-9, rtol=1e-7)
    # and it is not the unweighted fit (forgetting changes the answer)
    if lam < 1.0:
        assert np.abs(theta[0] - _weighted_ls(Phi, T, theta0, p0, 1.0)[0]).max() > 1e-3


def test_learner_rls_fits_the_augmented_output_layer_by_least_squares(
    rng: np.random.Generator,
) -> None:
    """With lambda = 1 the learner's output layer and linear term are the regularised
    least-squares fit over [tanh hidden features, 1, x] of every sample seen."""
    p = _net(rng, velocity=True, layout="all_voltages")
    p0 = 10.0
    cfg = OnlineConfig(method="rls", forgetting=1.0, covariance_init=p0, change_factor=0.0)
    lr = OnlineLearner(p, cfg)
    q, dq, V = _samples(rng, 60)
    q_next = q + 0.05 * np.sin(q + V / 24.0)
    dq_next = dq + 0.3 * np.cos(dq)
    for k in range(60):
        lr.update(q[k], dq[k], V[k], q_next[k], dq_next[k])
    x = p.inputs(q, dq, V)  # (4, N, 12)
    t = p.targets(q, dq, q_next, dq_next)  # (4, N, 2)
    W1, b1 = p.weights[0], p.biases[0]
    got = lr.params
    assert got.linear is not None
    np.testing.assert_array_equal(got.weights[0], W1)  # hidden layer untouched
    for i in range(4):
        h = np.tanh(x[i] @ W1[i].T + b1[i])
        Phi = np.concatenate([h, np.ones((60, 1)), x[i]], axis=1)
        theta0 = np.concatenate([p.weights[1][i], p.biases[1][i][:, None], np.zeros((2, 12))], 1)
        ref, _ = _weighted_ls(Phi, t[i], theta0, p0, 1.0)
        nh = h.shape[1]
        np.testing.assert_allclose(got.weights[1][i], ref[:, :nh], atol=1e-8, rtol=0)
        np.testing.assert_allclose(got.biases[1][i], ref[:, nh], atol=1e-8, rtol=0)
        np.testing.assert_allclose(got.linear[i], ref[:, nh + 1 :], atol=1e-8, rtol=0)
    # the predictor uses the linear term: equals the parameter set's own prediction
    fq, fdq = lr.predictor.step(q, dq, V)
    pq, pdq = got.predict(q, dq, V)
    np.testing.assert_allclose(fq, pq, atol=1e-12, rtol=0)
    np.testing.assert_allclose(fdq, pdq, atol=1e-12, rtol=0)


def _kalman(w0, P0, Hs, zs, R, Q):
    """Textbook Kalman filter for the random walk w(k+1) = w(k) + v, z = H w + n (Joseph form)."""
    w, P = w0.copy(), P0.copy()
    n = w.size
    for H, z in zip(Hs, zs, strict=True):
        S = H @ P @ H.T + R * np.eye(H.shape[0])
        K = P @ H.T @ np.linalg.inv(S)
        w = w + K @ (z - H @ w)
        IKH = np.eye(n) - K @ H
        P = IKH @ P @ IKH.T + K @ (R * np.eye(H.shape[0])) @ K.T
        P = P + Q * np.eye(n)
    return w, P


def test_ekf_step_on_a_linear_model_equals_the_kalman_filter(rng: np.random.Generator) -> None:
    n, O, N = 6, 2, 30
    Hs = rng.normal(size=(N, O, n))
    zs = rng.normal(size=(N, O))
    w0 = rng.normal(size=n)
    P0 = 2.0 * np.eye(n)
    w, P = w0[None].copy(), P0[None].copy()
    for H, z in zip(Hs, zs, strict=True):
        w, P = ekf_step(w, P, H[None], (z - H @ w[0])[None], 0.05, 1e-3)
    w_ref, P_ref = _kalman(w0, P0, Hs, zs, 0.05, 1e-3)
    np.testing.assert_allclose(w[0], w_ref, atol=1e-10, rtol=0)
    np.testing.assert_allclose(P[0], P_ref, atol=1e-10, rtol=0)


@pytest.mark.parametrize("velocity", [False, True])
def test_learner_ekf_on_a_linear_net_is_the_kalman_filter(
    velocity: bool, rng: np.random.Generator
) -> None:
    """A net without hidden layer is linear in its weights: the EKF is then exact."""
    p = _net(rng, hidden=(), velocity=velocity)
    R, Q, p0 = 0.02, 1e-4, 0.5
    cfg = OnlineConfig(
        method="ekf", measurement_noise=R, process_noise=Q, covariance_init=p0, change_factor=0.0
    )
    lr = OnlineLearner(p, cfg)
    q, dq, V = _samples(rng, 25)
    q_next = q + 0.02 * rng.normal(size=q.shape)
    dq_next = dq + 0.2 * rng.normal(size=q.shape)
    for k in range(25):
        lr.update(q[k], dq[k], V[k], q_next[k], dq_next[k])
    x = p.inputs(q, dq, V)
    t = p.targets(q, dq, q_next, dq_next)
    no, ni = p.n_out, p.n_in
    for i in range(4):
        # flat order: W (no, ni) row-major, then b (no,)
        Hs = []
        for k in range(25):
            H = np.zeros((no, no * ni + no))
            for o in range(no):
                H[o, o * ni : (o + 1) * ni] = x[i, k]
                H[o, no * ni + o] = 1.0
            Hs.append(H)
        w0 = p.flat()[i]
        w_ref, _ = _kalman(w0, p0 * np.eye(w0.size), Hs, t[i], R, Q)
        np.testing.assert_allclose(lr.params.flat()[i], w_ref, atol=1e-9, rtol=0)


def _prequential_after_change(
    method: str, rng: np.random.Generator, **kw
) -> tuple[np.ndarray, np.ndarray]:
    """One-step errors [rad] (largest over the joints, before each update) of the learner and
    of the unadapted nets on a stream whose true increment function jumps by a known affine
    function of state and input at sample 100; from the change on."""
    p_true = _net(rng, hidden=(10,), layout="all_voltages", fitted=True)
    lr = OnlineLearner(p_true, OnlineConfig(method=method, **kw))
    n, k0 = 260, 100
    q, dq, V = _samples(rng, n)
    A = rng.normal(0, 0.02, (4, 4))
    B = rng.normal(0, 0.02, (4, 4))
    err, frozen = np.zeros(n), np.zeros(n)
    for k in range(n):
        qn, dqn = p_true.predict(q[k], dq[k], V[k])
        q0 = qn.copy()
        if k >= k0:  # the change: an offset plus a drift affine in the state and the input
            qn = qn + 0.08 + (A @ q[k] + B @ (V[k] / 24.0))[None]
        pred, _ = lr.predictor.step(q[k], dq[k], V[k])
        err[k] = np.abs(pred - qn).max()
        frozen[k] = np.abs(q0 - qn).max()
        lr.update(q[k], dq[k], V[k], qn[0], dqn[0])
    assert lr.n_changes >= 1
    return err[k0:], frozen[k0:]


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt((a**2).mean()))


def test_rls_recovers_from_an_abrupt_change(rng: np.random.Generator) -> None:
    err, frozen = _prequential_after_change("rls", rng, forgetting=0.98, covariance_init=10.0)
    assert err[0] > 0.05  # the change is seen
    # the change is affine in the raw regressors, which the augmented output layer holds:
    # from 80 samples after it on, every one-step error is below 5 % of the change
    assert err[80:].max() < 0.05 * _rms(frozen), (err[80:].max(), _rms(frozen))


def test_ekf_recovers_from_an_abrupt_change(rng: np.random.Generator) -> None:
    err, frozen = _prequential_after_change(
        "ekf", rng, covariance_init=0.1, process_noise=1e-5, measurement_noise=0.1
    )
    assert err[0] > 0.05
    # all weights of a tanh net follow the change only approximately: from 40 samples
    # after it on, the RMS one-step error is below half the unadapted nets'
    assert _rms(err[40:]) < 0.5 * _rms(frozen[40:]), (_rms(err[40:]), _rms(frozen[40:]))


@pytest.mark.parametrize("method", ["rls", "ekf"])
@pytest.mark.parametrize("layout,velocity", [("paper", False), ("all_voltages", True)])
def test_fuzzed_inputs_never_give_non_finite_weights(
    method: str, layout: str, velocity: bool, rng: np.random.Generator
) -> None:
    p = _net(rng, hidden=(8,), layout=layout, velocity=velocity)
    cfg = OnlineConfig(method=method, forgetting=0.9, covariance_init=1e3, process_noise=1.0)
    lr = OnlineLearner(p, cfg)
    scales = [0.0, 1e-300, 1e-8, 1.0, 1e3, 1e8, 1e150, 1e300]
    same = _samples(rng, 1)
    with np.errstate(all="ignore"):  # the extreme samples overflow on purpose
        _fuzz(lr, rng, scales, same)
    with pytest.raises(NmpcError, match="non-finite"):
        lr.update(np.full(4, np.nan), np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(4))


def _fuzz(lr: OnlineLearner, rng: np.random.Generator, scales, same) -> None:
    for k in range(300):
        if k % 3 == 0:  # no excitation: the same sample again and again
            q, dq, V = (a[0] for a in same)
        else:
            sc = scales[rng.integers(len(scales))]
            q, dq, V = (a[0] * sc for a in _samples(rng, 1))
        tsc = scales[rng.integers(len(scales))]
        q_next = q + tsc * rng.normal(size=4)
        dq_next = dq + tsc * rng.normal(size=4)
        lr.update(q, dq, V, q_next, dq_next)
        pp = lr.params
        assert all(np.isfinite(w).all() for w in (*pp.weights, *pp.biases))
        assert pp.linear is None or np.isfinite(pp.linear).all()
        assert lr._P is not None and np.isfinite(lr._P).all()


def test_reset_restores_offline_weights_and_covariance(rng: np.random.Generator) -> None:
    p = _net(rng)
    lr = OnlineLearner(p, OnlineConfig(method="rls", covariance_init=2.0))
    q, dq, V = _samples(rng, 10)
    for k in range(10):
        lr.update(q[k], dq[k], V[k], q[k] + 0.01, dq[k])
    assert np.abs(lr.params.linear).max() > 0
    lr.reset()
    assert np.array_equal(lr.params.linear, np.zeros_like(lr.params.linear))
    np.testing.assert_array_equal(lr.params.weights[-1], p.weights[-1])
    np.testing.assert_array_equal(lr._P, np.broadcast_to(2.0 * np.eye(lr._P.shape[1]), lr._P.shape))
