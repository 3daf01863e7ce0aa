"""Context models (``[model] context``) and their online filter (``[online] method =
"context"``): the folded first-layer form against the net with extra inputs, the context
Jacobian against finite differences, training against a known family of plants, and
the filter after an abrupt change."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pydantic import ValidationError

from nmpc import NmpcError
from nmpc.controller.fastpred import NetParams
from nmpc.controller.learner import OnlineLearner
from nmpc.controller.model import NeuralModel, load_model, save_model
from nmpc.controller.train import fit, fit_normalisation, fit_shared_context
from nmpc.data.types import Transitions
from nmpc.workflows.schema import ModelConfig, OnlineConfig, TrainConfig, builtin_workflow

K = 1


def _teacher(rng: np.random.Generator, k: int = K, hidden: int = 8) -> tuple[NetParams, np.ndarray]:
    """Random all-voltage nets (q and dq outputs) whose inputs are normalised for
    :func:`_samples`, and context weights U (4, hidden, k) of a strong context effect."""
    ni, no = 12, 2
    ws = (rng.normal(0, 0.5, (4, hidden, ni)), rng.normal(0, 0.5, (4, no, hidden)))
    bs = (rng.normal(0, 0.1, (4, hidden)), rng.normal(0, 0.1, (4, no)))
    U = rng.normal(0, 0.8, (4, hidden, k))
    p = NetParams(
        weights=ws,
        biases=bs,
        x_mean=np.zeros((4, ni)),
        x_std=np.tile([10.0] * 4 + [0.8] * 4 + [1.5] * 4, (4, 1)),
        y_mean=np.zeros((4, no)),
        y_std=np.full((4, no), 0.02),
        Ts=0.1,
        predict_velocity=True,
        layout="all_voltages",
        context_weights=U,
        context=np.zeros((4, k)),
    )
    return p, U


def _samples(rng: np.random.Generator, n: int):
    return rng.normal(0, 0.8, (n, 4)), rng.normal(0, 1.5, (n, 4)), rng.uniform(-10, 10, (n, 4))


def _augmented(p: NetParams, U: np.ndarray) -> NetParams:
    """The same nets with the context as k extra (un-normalised) first-layer inputs."""
    w0 = np.concatenate([p.weights[0], U], axis=2)
    return replace(p, weights=(w0, *p.weights[1:]), context_weights=None, context=None)


def test_folded_context_equals_the_net_with_context_inputs(rng: np.random.Generator) -> None:
    p, U = _teacher(rng, k=2)
    pa = _augmented(p, U)
    x = p.inputs(*_samples(rng, 30))
    z = rng.normal(size=(4, 2))
    pz = p.with_context(z)
    xa = np.concatenate([x, np.broadcast_to(z[:, None, :], (4, 30, 2))], axis=2)
    np.testing.assert_allclose(pz.forward(x), pa.forward(xa), rtol=0, atol=1e-12)
    # moving back to z = 0 restores the biases
    np.testing.assert_allclose(pz.with_context(np.zeros((4, 2))).biases[0], p.biases[0], atol=1e-12)
    np.testing.assert_array_equal(pz.context, z)


def test_context_jacobian_matches_finite_differences(rng: np.random.Generator) -> None:
    p, _ = _teacher(rng, k=2)
    x = p.inputs(*_samples(rng, 5))
    z = rng.normal(size=(4, 2))
    y, J = p.with_context(z).context_jacobian(x)
    h = 1e-6
    for j in range(2):
        dz = np.zeros((4, 2))
        dz[:, j] = h
        fd = (p.with_context(z + dz).forward(x) - p.with_context(z - dz).forward(x)) / (2 * h)
        np.testing.assert_allclose(J[..., j], fd, rtol=1e-6, atol=1e-9)


def test_nets_without_context_refuse_context_calls(rng: np.random.Generator) -> None:
    p, _ = _teacher(rng)
    plain = replace(p, context_weights=None, context=None)
    assert plain.n_context == 0
    with pytest.raises(NmpcError, match="no context"):
        plain.with_context(np.zeros((4, 1)))
    with pytest.raises(NmpcError, match="context model"):
        OnlineLearner(plain, OnlineConfig(method="context"))


def test_filter_one_step_is_the_linearised_kalman_update(rng: np.random.Generator) -> None:
    p, _ = _teacher(rng)
    R, P0 = 0.05, 0.7
    lr = OnlineLearner(
        p,
        OnlineConfig(
            method="context",
            covariance_init=P0,
            measurement_noise=R,
            process_noise=0.0,
            change_factor=0.0,
            context_iterations=1,
            context_bound=1e3,
        ),
    )
    q, dq, V = (a[0] for a in _samples(rng, 1))
    qn, dqn = q + 0.01, dq - 0.2
    x = p.inputs(q, dq, V)
    t = p.targets(q, dq, qn, dqn)[:, 0]
    y, H = p.context_jacobian(x)
    lr.update(q, dq, V, qn, dqn)
    for i in range(4):
        Hi = H[i, 0]  # (O, k)
        S = Hi @ (P0 * Hi.T) + R * np.eye(2)
        Kg = P0 * Hi.T @ np.linalg.inv(S)
        z_ref = Kg @ (t[i] - y[i, 0])
        np.testing.assert_allclose(lr.params.context[i], z_ref, rtol=1e-10, atol=1e-12)
    # and the nets are those of the new context
    np.testing.assert_allclose(
        lr.params.forward(x), p.with_context(lr.params.context).forward(x), atol=1e-12
    )
    # the default bound keeps the context near the training family
    lb = OnlineLearner(p, lr.cfg.model_copy(update={"context_bound": 4.0}))
    lb.update(q, dq, V, qn, dqn)
    assert np.abs(lr.params.context).max() > 4.0 and np.abs(lb.params.context).max() == 4.0


def test_filter_finds_the_new_plant_within_a_few_samples(rng: np.random.Generator) -> None:
    """A stream from the teacher at context z_a switches to z_b at sample 60: the filter's
    one-step error falls below 5 % of the unadapted error within 5 samples."""
    p, _ = _teacher(rng)
    z_a, z_b = np.full((4, 1), -0.8), np.full((4, 1), 1.2)
    lr = OnlineLearner(
        p,
        OnlineConfig(
            method="context", covariance_init=1.0, process_noise=1e-3, measurement_noise=1e-3
        ),
    )
    n, k0 = 120, 60
    q, dq, V = _samples(rng, n)
    err, stale = np.zeros(n), np.zeros(n)
    for k in range(n):
        truth = p.with_context(z_a if k < k0 else z_b)
        qn, dqn = truth.predict(q[k], dq[k], V[k])
        pred, _ = lr.predictor.step(q[k], dq[k], V[k])
        err[k] = np.abs(pred - qn).max()
        stale[k] = np.abs(p.with_context(z_a).predict(q[k], dq[k], V[k])[0] - qn).max()
        lr.update(q[k], dq[k], V[k], qn[0], dqn[0])
    assert err[k0] > 0.5 * stale[k0] > 0  # the change is seen
    rms_stale = float(np.sqrt((stale[k0:] ** 2).mean()))
    assert err[k0 + 5 :].max() < 0.05 * rms_stale, (err[k0 + 5 :].max(), rms_stale)
    np.testing.assert_allclose(lr.params.context, z_b, atol=0.05)
    assert np.isfinite(lr._P).all()


def _family_data(rng: np.random.Generator, p: NetParams, z_eps: np.ndarray, n: int) -> Transitions:
    """n transitions per episode of the teacher at each episode's context (plus noise)."""
    parts = []
    for e, z in enumerate(z_eps):
        q, dq, V = _samples(rng, n)
        qn, dqn = p.with_context(np.full((4, 1), z)).predict(q, dq, V)
        qn = qn + rng.normal(0, 1e-4, qn.shape)
        parts.append((np.full(n, e), q, dq, V, qn, dqn))
    ep, q, dq, V, qn, dqn = (np.concatenate(c) for c in zip(*parts, strict=True))
    k = np.tile(np.arange(n), len(z_eps))
    return Transitions(
        episode=ep.astype(np.int64),
        k=k.astype(np.int64),
        t=0.1 * k,
        q=q,
        dq=dq,
        V=V,
        q_next=qn,
        dq_next=dqn,
        payload_mass=np.zeros(len(ep)),
    )


def _fit_family(
    rng: np.random.Generator, z_tr: np.ndarray, z_va: np.ndarray, train: TrainConfig
) -> tuple[Transitions, Transitions, NeuralModel, dict]:
    """A teacher family's training and held-out episodes (150 rows each, at contexts
    ``z_tr`` / ``z_va``) and a context model fitted to them (patience off, episode 3 the
    reference): (train, held-out, model, history)."""
    p, _ = _teacher(rng, hidden=6)
    tr = _family_data(rng, p, z_tr, 150)
    va = _family_data(rng, p, z_va, 150)
    cfg = ModelConfig(inputs="all_voltages", predict_velocity=True, hidden=(10,), context=1)
    model = NeuralModel(cfg, 0.1, *fit_normalisation(tr, cfg))
    train = train.model_copy(update={"patience": train.max_epochs})
    hist = fit(model, tr, va, train, seed=0, reference_episodes=np.array([3]))
    return tr, va, model, hist


def test_training_learns_the_family_of_plants(rng: np.random.Generator, tmp_path) -> None:
    """Episodes of a known one-parameter family: training recovers each episode's parameter
    (up to an affine map, the reference episode at 0) and, with a held-out episode's context fitted, predicts it far
    better than the average plant does; the artefact keeps the context weights."""
    z_tr = np.linspace(-1.5, 1.5, 8)
    z_va = np.array([-1.0, 1.3])
    tr, va, model, hist = _fit_family(rng, z_tr, z_va, TrainConfig(max_epochs=60, restarts=5))
    cfg = model.cfg
    # one training can leave a net in a minimum that ignores its context (2 of 24 nets over
    # six initial seeds here); with three restarts, the best per net on the validation
    # episodes, none of 24 did (five here: the suite must not depend on the thread count)
    assert hist["restarts"] == 5
    z_learned = np.asarray(hist["context"]["z"])[:, :, 0]  # (E, 4)
    for i in range(4):
        assert abs(np.corrcoef(z_learned[:, i], z_tr)[0, 1]) > 0.97
        # whitened, with the reference episode at z = 0
        assert abs(z_learned[3, i]) < 1e-9 and abs(z_learned[:, i].std() - 1) < 1e-6
    m = model.params()
    # a held-out episode: fit its context with the online filter, compare one-step errors
    for e, _ in enumerate(z_va):
        rows = va.episode == e
        q, dq, V, qn, dqn = (a[rows] for a in (va.q, va.dq, va.V, va.q_next, va.dq_next))
        lr = OnlineLearner(
            m,
            OnlineConfig(
                method="context", process_noise=0.0, measurement_noise=1e-2, change_factor=0.0
            ),
        )
        for j in range(20):
            lr.update(q[j], dq[j], V[j], qn[j], dqn[j])
        err_fit = lr.params.predict(q[20:], dq[20:], V[20:])[0] - qn[20:]
        err_avg = m.predict(q[20:], dq[20:], V[20:])[0] - qn[20:]
        assert np.sqrt((err_fit**2).mean()) < 0.3 * np.sqrt((err_avg**2).mean())
    # round trip through the artefact
    wf = builtin_workflow("fast")
    wf = wf.model_copy(update={"model": cfg, "Ts": 0.1})
    out = save_model(model, tmp_path / "m")
    back = load_model(out, wf).params()
    np.testing.assert_array_equal(back.context_weights, m.context_weights)
    np.testing.assert_array_equal(back.context_map, m.context_map)
    # one plant parameter: the four nets' contexts lie on one axis
    assert hist["context"]["shared_axes_explained"] > 0.97
    np.testing.assert_array_equal(back.biases[0], m.biases[0])


def test_shared_context_fit_recovers_the_generating_contexts(rng: np.random.Generator) -> None:
    """Episodes of a teacher whose four nets sit at z_i = A_i s_e (A known): with the
    weights fixed, the shared fit finds every s_e from the four nets together."""
    p, U = _teacher(rng, hidden=6)
    A = rng.uniform(0.5, 1.5, (4, 1, 1)) * rng.choice([-1.0, 1.0], (4, 1, 1))
    s_true = np.array([-1.2, -0.4, 0.3, 0.9, 1.4])
    parts = []
    for e, se in enumerate(s_true):
        q, dq, V = _samples(rng, 60)
        qn, dqn = p.with_context(A[:, :, 0] * se).predict(q, dq, V)
        parts.append((np.full(60, e), q, dq, V, qn, dqn))
    ep, q, dq, V, qn, dqn = (np.concatenate(c) for c in zip(*parts, strict=True))
    x = p.inputs(q, dq, V)
    t = p.targets(q, dq, qn, dqn)
    inv = np.unique(ep, return_inverse=True)[1]
    s = fit_shared_context(_augmented(p, U), x, t, inv, np.zeros((5, 1)), A, steps=20)
    np.testing.assert_allclose(s[:, 0], s_true, atol=1e-4)


def test_shared_training_gives_one_context_per_episode(rng: np.random.Generator) -> None:
    """``[train] context_shared``: the four nets' whitened contexts of each training
    episode are equal (one axis explains all), they follow the generating parameter, and
    a held-out episode at its shared fitted context is predicted far better than at the
    average plant."""
    z_tr = np.linspace(-1.5, 1.5, 8)
    cfg = TrainConfig(max_epochs=60, restarts=2, context_shared=True)
    _, va, model, hist = _fit_family(rng, z_tr, np.array([-1.0, 1.3]), cfg)
    z = np.asarray(hist["context"]["z"])[:, :, 0]  # (E, 4)
    np.testing.assert_allclose(z, np.repeat(z[:, :1], 4, axis=1), atol=1e-12)
    assert abs(np.corrcoef(z[:, 0], z_tr)[0, 1]) > 0.97
    assert abs(z[3, 0]) < 1e-9 and abs(z[:, 0].std() - 1) < 1e-6  # whitened at the reference
    assert hist["context"]["shared_axes_explained"] > 1 - 1e-9
    assert len(set(hist["best_epoch"])) == 1  # the four nets from one epoch
    m = model.params()
    assert m.context_map is not None
    for e in range(2):
        rows = va.episode == e
        q, dq, V, qn, dqn = (a[rows] for a in (va.q, va.dq, va.V, va.q_next, va.dq_next))
        x, t = m.inputs(q, dq, V), m.targets(q, dq, qn, dqn)
        aug = _augmented(m, m.context_weights)
        s = fit_shared_context(
            aug, x, t, np.zeros(len(q), np.int64), np.zeros((1, 1)), m.context_map
        )
        z_e = np.einsum("ikl,l->ik", m.context_map, s[0])
        err_fit = m.with_context(z_e).predict(q, dq, V)[0] - qn
        err_avg = m.predict(q, dq, V)[0] - qn
        assert np.sqrt((err_fit**2).mean()) < 0.3 * np.sqrt((err_avg**2).mean())


def test_schema_refuses_inconsistent_context_settings() -> None:
    wf = builtin_workflow("fast").to_dict()
    with pytest.raises(ValidationError, match="needs train.optimizer = 'lm'"):
        type(builtin_workflow("fast")).model_validate(
            {
                **wf,
                "model": {**wf["model"], "context": 1},
                "train": {**wf["train"], "optimizer": "adam"},
            }
        )
    with pytest.raises(ValidationError, match="needs a context model"):
        type(builtin_workflow("fast")).model_validate(
            {**wf, "online": {**wf["online"], "method": "context"}}
        )


def _map_cfg(R: float, P0: float, **kw: object) -> OnlineConfig:
    """A context filter that solves one sample's MAP problem: no process noise, no change
    test, 30 relinearisations."""
    return OnlineConfig(
        method="context",
        covariance_init=P0,
        measurement_noise=R,
        process_noise=0.0,
        change_factor=0.0,
        context_iterations=30,
        **kw,
    )


def test_iterated_step_is_the_one_sample_map_estimate(rng: np.random.Generator) -> None:
    """With enough relinearisations the context step solves
    min |t - y(z)|^2 / R + |z - z0|^2 / P0 (its gradient vanishes at the result)."""
    p, _ = _teacher(rng)
    R, P0 = 1e-2, 2.0
    cfg = _map_cfg(R, P0)
    lr = OnlineLearner(p, cfg)
    q, dq, V = (a[0] for a in _samples(rng, 1))
    truth = p.with_context(np.full((4, 1), 1.5))
    qn, dqn = truth.predict(q, dq, V)
    lr.update(q, dq, V, qn[0], dqn[0])
    z = lr.params.context
    x = p.inputs(q, dq, V)
    t = p.targets(q, dq, qn, dqn)[:, 0]
    y, H = p.with_context(z).context_jacobian(x)
    grad = np.einsum("iok,io->ik", H[:, 0], t - y[:, 0]) / R - z / P0
    assert np.abs(grad).max() < 1e-6 * (1 + np.abs(z / P0).max())
    # the plain EKF step (one linearisation) stops short of it on this nonlinear net
    lr1 = OnlineLearner(p, cfg.model_copy(update={"context_iterations": 1}))
    lr1.update(q, dq, V, qn[0], dqn[0])
    assert np.abs(lr1.params.context - z).max() > 1e-3


@pytest.mark.parametrize("kernel", [True, False])
def test_iterated_shared_step_is_the_one_sample_map_estimate(
    rng: np.random.Generator, kernel: bool
) -> None:
    """The shared context's relinearised step solves the same one-sample MAP problem,
    min_s |t - y(M s)|^2 / R + |s - s0|^2 / P0, compiled and in numpy: its minimiser from
    a bounded scalar search (scipy, an independent oracle) within 1e-6."""
    from scipy.optimize import minimize_scalar

    p, _ = _teacher(rng)
    M = np.array([1.5, -0.7, 1.1, -1.3]).reshape(4, 1, 1)
    p = replace(p, context_map=M)
    R, P0 = 1e-2, 1.0
    cfg = _map_cfg(R, P0, context_shared=True)
    lr = OnlineLearner(p, cfg)
    assert lr._use_kernel  # numba is a dependency: the compiled step is the default
    lr._use_kernel = kernel
    q, dq, V = (a[0] for a in _samples(rng, 1))
    qn, dqn = p.with_context(M[:, :, 0] * 2.0).predict(q, dq, V)
    lr.update(q, dq, V, qn[0], dqn[0])
    x = p.inputs(q, dq, V)
    t = p.targets(q, dq, qn, dqn)[:, 0]

    def objective(sv: float) -> float:
        y = p.with_context(M[:, :, 0] * sv).forward(x)[:, 0]
        return float(((t - y) ** 2).sum() / R + sv**2 / P0)

    ref = minimize_scalar(objective, bounds=(-4.0, 4.0), method="bounded", options={"xatol": 1e-10})
    assert abs(lr._s[0] - ref.x) < 1e-6, (lr._s[0], ref.x)
    lr1 = OnlineLearner(p, cfg.model_copy(update={"context_iterations": 1}))
    lr1._use_kernel = kernel
    lr1.update(q, dq, V, qn[0], dqn[0])
    assert abs(lr1._s[0] - ref.x) > 1e-3  # one linearisation stops short on this net


@pytest.mark.parametrize("kernel", [True, False])
def test_context_search_starts_the_step_after_a_change_at_the_global_map(
    rng: np.random.Generator, kernel: bool
) -> None:
    """``context_search``: at a detected change the shared context's first step starts from
    the best grid point, so its relinearisations end at the global minimiser of that
    sample's MAP cost (a dense brute-force grid, refined by a bounded scalar search: an
    independent oracle), compiled and in numpy; with one linearisation it lands much
    closer to it than the plain step from s0; ``context_search_threshold`` keeps the plain
    step where its result is consistent with the sample."""
    from scipy.optimize import minimize_scalar

    p, _ = _teacher(rng)
    M = np.array([1.5, -0.7, 1.1, -1.3]).reshape(4, 1, 1)
    p = replace(p, context_map=M)
    R, P0, bound = 1e-2, 1.0, 4.0
    base = {
        "method": "context",
        "context_shared": True,
        "covariance_init": P0,
        "measurement_noise": R,
        "process_noise": 0.0,
        "context_iterations": 30,
        "context_bound": bound,
        "window": 20,
        "change_factor": 10.0,
        "change_min_deg": 0.0,
    }
    q, dq, V = _samples(rng, 31)
    s_true = [0.0] * 30 + [-3.3]
    found = {}
    runs = ((41, 30, 0.0), (41, 1, 0.0), (0, 1, 0.0), (41, 1, 9.0), (41, 1, 1e12))
    for search, iterations, threshold in runs:
        cfg = OnlineConfig(
            **base | {"context_iterations": iterations},
            context_search=search,
            context_search_threshold=threshold,
        )
        lr = OnlineLearner(p, cfg)
        lr._use_kernel = kernel
        for k in range(31):
            truth = p.with_context(M[:, :, 0] * s_true[k])
            qn, dqn = truth.predict(q[k], dq[k], V[k])
            s_before = float(lr._s[0])
            r = lr.update(q[k], dq[k], V[k], qn[0], dqn[0])
        assert r["change"]  # the jump was detected at the last sample
        found[search, iterations, threshold] = float(lr._s[0])
    x = p.inputs(q[30], dq[30], V[30])
    qn, dqn = p.with_context(M[:, :, 0] * s_true[30]).predict(q[30], dq[30], V[30])
    t = p.targets(q[30], dq[30], qn, dqn)[:, 0]

    def objective(sv: float) -> float:
        y = p.with_context(M[:, :, 0] * sv).forward(x)[:, 0]
        return float(((t - y) ** 2).sum() / R + (sv - s_before) ** 2 / P0)

    dense = np.linspace(-bound, bound, 4001)
    best = dense[int(np.argmin([objective(v) for v in dense]))]
    ref = minimize_scalar(
        objective, bounds=(best - 0.01, best + 0.01), method="bounded", options={"xatol": 1e-10}
    )
    assert abs(found[41, 30, 0.0] - ref.x) < 1e-6, (found, ref.x)
    # one linearisation (the workflows' setting): from the grid point it lands close to the
    # MAP, from s0 it stops short
    plain, searched = found[0, 1, 0.0], found[41, 1, 0.0]
    assert abs(searched - ref.x) < 0.1 * abs(plain - ref.x), (found, ref.x)
    # the threshold: the plain step's result costs far more than the grid's best here, so
    # at 9 the search is used; with an unreachable threshold the plain step is kept
    e = t - p.with_context(M[:, :, 0] * plain).forward(x)[:, 0]
    c_plain = float((e**2).sum() / R + (plain - s_before) ** 2 / P0)
    assert c_plain - objective(ref.x) > 9.0
    assert found[41, 1, 9.0] == searched and found[41, 1, 1e12] == plain
    with pytest.raises(NmpcError, match="context_search needs a shared"):
        OnlineLearner(replace(p, context_map=None), OnlineConfig(**base, context_search=9))


@pytest.mark.parametrize("kernel", [True, False])
def test_context_change_gain_over_relaxes_only_the_change_sample(
    rng: np.random.Generator, kernel: bool
) -> None:
    """``context_change_gain = g``: on the sample that detects a change the shared context
    moves g times as far as with the filter's own step from where it was (clipped to the
    bound), the nets' predictions are those of the nets at that context, and every other
    update is the filter's: before the change the runs with and without the gain agree
    exactly, compiled and in numpy."""
    p, _ = _teacher(rng)
    M = np.array([1.5, -0.7, 1.1, -1.3]).reshape(4, 1, 1)
    p = replace(p, context_map=M)
    base = {
        "method": "context",
        "context_shared": True,
        "covariance_init": 1.0,
        "measurement_noise": 1e-2,
        "process_noise": 1e-4,
        "context_bound": 4.0,
        "window": 20,
        "change_factor": 10.0,
        "change_min_deg": 0.0,
    }
    q, dq, V = _samples(rng, 32)
    s_true = [0.2] * 30 + [-1.5, -1.5]
    runs = {}
    for gain in (1.0, 1.3, 3.0):
        lr = OnlineLearner(p, OnlineConfig(**base, context_change_gain=gain))
        lr._use_kernel = kernel
        s_hist, changes = [], []
        for k in range(31):
            truth = p.with_context(M[:, :, 0] * s_true[k])
            qn, dqn = truth.predict(q[k], dq[k], V[k])
            s_hist.append(float(lr._s[0]))
            changes.append(lr.update(q[k], dq[k], V[k], qn[0], dqn[0])["change"])
        s_hist.append(float(lr._s[0]))
        runs[gain] = (np.array(s_hist), changes, lr)
    s1, ch1, _ = runs[1.0]
    assert ch1[30] and not any(ch1[1:30])  # the change is detected at its first sample
    step = s1[31] - s1[30]
    assert abs(step) > 0.1
    for gain in (1.3, 3.0):
        sg, chg, lr = runs[gain]
        assert chg == ch1
        np.testing.assert_array_equal(sg[:31], s1[:31])  # before the change: the filter's own
        expected = float(np.clip(s1[30] + gain * step, -4.0, 4.0))
        assert abs(sg[31] - expected) < 1e-12, (gain, sg[31], expected)
        # the predictor and the learner's nets are the nets at the over-relaxed context
        x = p.inputs(q[31], dq[31], V[31])
        np.testing.assert_allclose(
            lr.params.forward(x), p.with_context(M[:, :, 0] * sg[31]).forward(x), atol=1e-12
        )
        q_roll, _ = lr.predictor.rollout(q[31], dq[31], V[31][None])
        q_net, _ = lr.params.predict(q[31], dq[31], V[31])
        np.testing.assert_allclose(q_roll[0], q_net[0], rtol=0.0, atol=1e-12)
    with pytest.raises(ValidationError):
        OnlineConfig(**base, context_change_gain=0.5)


@pytest.mark.parametrize("method", ["rls", "ekf", "lm"])
def test_context_only_settings_leave_the_other_rules_alone(
    rng: np.random.Generator, method: str
) -> None:
    """A workflow that inherits a context filter's settings (context_shared,
    context_search, context_change_gain) and changes only ``method`` runs that method on
    the context model as if those settings were absent, through a detected change (they
    once made the search read a covariance that only the context rule keeps)."""
    p, _ = _teacher(rng)
    M = np.array([1.5, -0.7, 1.1, -1.3]).reshape(4, 1, 1)
    p = replace(p, context_map=M)
    base = {
        "method": method,
        "covariance_init": 1.0,
        "window": 20,
        "change_factor": 10.0,
        "change_min_deg": 1e-3,
    }
    context_only = {"context_shared": True, "context_search": 41, "context_change_gain": 2.0}
    q, dq, V = _samples(rng, 40)
    s_true = [0.0] * 30 + [-3.0] * 10
    runs = []
    for extra in ({}, context_only):
        lr = OnlineLearner(p, OnlineConfig(**base, **extra))
        changes = []
        for k in range(40):
            qn, dqn = p.with_context(M[:, :, 0] * s_true[k]).predict(q[k], dq[k], V[k])
            changes.append(lr.update(q[k], dq[k], V[k], qn[0], dqn[0])["change"])
        runs.append((changes, lr.params.flat(), lr._s.copy()))
    (ch0, w0, s0), (ch1, w1, s1) = runs
    assert any(ch0[30:]) and not any(ch0[:30]) and ch0 == ch1
    assert np.all(np.isfinite(w0)) and not np.array_equal(w0, p.flat())  # it learned
    np.testing.assert_array_equal(w1, w0)
    np.testing.assert_array_equal(s1, s0)


def _offset_stream(
    lr: OnlineLearner,
    p: NetParams,
    q: np.ndarray,
    dq: np.ndarray,
    V: np.ndarray,
    check_finite: bool = False,
) -> np.ndarray:
    """Feed ``lr`` the teacher ``p``'s transitions with an offset of 0.01 on q(k+1) from
    sample 50 on (a change no context explains); the one-step errors before each update."""
    e = np.zeros(len(q))
    for k in range(len(q)):
        qn, dqn = p.predict(q[k], dq[k], V[k])
        qn = qn + (0.01 if k >= 50 else 0.0)
        pred, _ = lr.predictor.step(q[k], dq[k], V[k])
        e[k] = np.abs(pred - qn).max()
        lr.update(q[k], dq[k], V[k], qn[0], dqn[0])
        if check_finite:
            assert np.isfinite(lr.params.flat()).all()
    return e


def test_residual_rule_follows_a_change_outside_the_family(rng: np.random.Generator) -> None:
    """A change no context explains (an offset on the increments): the context filter alone
    keeps an error, with the RLS residual stage the error falls well below it."""
    p, _ = _teacher(rng)
    base = {"method": "context", "process_noise": 1e-3, "measurement_noise": 1e-3}
    errs = {}
    for residual in (False, True):
        lr = OnlineLearner(
            p,
            OnlineConfig(
                **base, context_residual=residual, residual_covariance_init=1.0, forgetting=0.98
            ),
        )
        e = _offset_stream(lr, p, *_samples(np.random.default_rng(5), 200))
        errs[residual] = float(np.sqrt((e[120:] ** 2).mean()))
    assert errs[True] < 0.5 * errs[False], errs


def test_shared_filter_finds_the_new_plant_from_all_nets(rng: np.random.Generator) -> None:
    """Contexts z_i = M_i s with one s for the four nets: the shared filter follows a jump
    of s within ten samples and recovers s itself."""
    p, _ = _teacher(rng)
    M = np.array([1.5, -0.7, 1.1, -1.3]).reshape(4, 1, 1)
    p = replace(p, context_map=M)
    lr = OnlineLearner(
        p,
        OnlineConfig(
            method="context",
            context_shared=True,
            process_noise=1e-4,
            measurement_noise=1e-3,
            window=20,
        ),
    )
    n, k0, s_b = 100, 50, 1.4
    q, dq, V = _samples(rng, n)
    err, stale = np.zeros(n), np.zeros(n)
    for k in range(n):
        s = 0.0 if k < k0 else s_b
        truth = p.with_context(M[:, :, 0] * s)
        qn, dqn = truth.predict(q[k], dq[k], V[k])
        pred, _ = lr.predictor.step(q[k], dq[k], V[k])
        err[k] = np.abs(pred - qn).max()
        stale[k] = np.abs(p.predict(q[k], dq[k], V[k])[0] - qn).max()
        lr.update(q[k], dq[k], V[k], qn[0], dqn[0])
    rms_stale = float(np.sqrt((stale[k0:] ** 2).mean()))
    assert err[k0] > 0.5 * stale[k0] > 0
    assert err[k0 + 10 :].max() < 0.05 * rms_stale, (err[k0 + 10 :].max(), rms_stale)
    assert abs(lr._s[0] - s_b) < 0.02
    np.testing.assert_allclose(lr.params.context, M[:, :, 0] * lr._s[0], atol=1e-12)
    lr.reset()
    assert lr._s[0] == 0.0 and lr._P.shape == (1, 1, 1)
    # building a learner warms its compiled step on a copy of its state: nothing moved
    fresh = OnlineLearner(p, lr.cfg)
    assert fresh._use_kernel and fresh._s[0] == 0.0 and fresh.n_updates == 0
    np.testing.assert_array_equal(fresh._P, lr.cfg.covariance_init * np.ones((1, 1, 1)))
    np.testing.assert_array_equal(fresh.params.biases[0], p.biases[0])


def test_bias_residual_removes_an_offset_and_leaves_the_voltage_response(
    rng: np.random.Generator,
) -> None:
    """``context_residual_terms = "bias"``: after an offset on the increments that no
    context explains, the residual on the output constant alone removes it (the error falls
    far below the filter's alone) and the nets' response to the voltages, d q(k+1) / d V,
    is the same as without the residual; with 'all' the residual changes that response."""
    p, _ = _teacher(rng)
    base = {"method": "context", "process_noise": 1e-3, "measurement_noise": 1e-3}
    q, dq, V = _samples(np.random.default_rng(5), 200)
    out = {}
    for terms in ("none", "bias", "all"):
        cfg = OnlineConfig(
            **base,
            context_residual=terms != "none",
            context_residual_terms="bias" if terms == "bias" else "all",
            residual_covariance_init=1.0,
            forgetting=0.98,
        )
        lr = OnlineLearner(p, cfg)
        assert not lr._use_kernel or terms != "bias"
        e = _offset_stream(lr, p, q, dq, V, check_finite=True)
        h = 1e-4
        dV = np.zeros(4)
        dV[1] = h
        gain = (
            lr.params.predict(q[0], dq[0], V[0] + dV)[0]
            - lr.params.predict(q[0], dq[0], V[0] - dV)[0]
        ) / (2 * h)
        out[terms] = (float(np.sqrt((e[120:] ** 2).mean())), gain, lr.params.context.copy())
    assert out["bias"][0] < 0.5 * out["none"][0], (out["bias"][0], out["none"][0])
    # the bias moves only the constant: the voltage response is the context's alone
    same_ctx = p.with_context(out["bias"][2])
    gain_ctx = (
        same_ctx.predict(q[0], dq[0], V[0] + dV)[0] - same_ctx.predict(q[0], dq[0], V[0] - dV)[0]
    ) / (2 * h)
    np.testing.assert_allclose(out["bias"][1], gain_ctx, rtol=1e-6, atol=1e-9)
    assert np.abs(out["all"][1] - out["bias"][1]).max() > 1e-6
