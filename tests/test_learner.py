"""Online learner: adaptation to a 20 kg payload, divergence guard, gradient check."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _model_data import make_dataset, small_workflow

from nmpc.controller.learner import OnlineLearner
from nmpc.controller.model import load_model
from nmpc.controller.train import train
from nmpc.data.collect import collect_transitions
from nmpc.data.types import Transitions
from nmpc.workflows.schema import OnlineConfig

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory: pytest.TempPathFactory):
    """A model trained on payload 0 data."""
    root = tmp_path_factory.mktemp("learner")
    ds = make_dataset(root / "p0.parquet", payload_kg=0.0)
    return load_model(train(ds, small_workflow(), root / "model", quiet=True))


@pytest.fixture(scope="module")
def stream20() -> Transitions:
    """One excitation episode of the plant carrying 20 kg at the tip."""
    tr, _ = collect_transitions(small_workflow(payload_kg=20.0, episodes=1, steps=150), seed=7)
    return tr


def _prequential(learner: OnlineLearner, tr: Transitions) -> np.ndarray:
    """|error| [rad] of the prediction of each sample made before learning from it, (N, 4)."""
    err = []
    for i in range(len(tr)):
        qn, _ = learner.predictor.step(tr.q[i], tr.dq[i], tr.V[i])
        err.append(qn[0] - tr.q_next[i])
        r = learner.update(tr.q[i], tr.dq[i], tr.V[i], tr.q_next[i], tr.dq_next[i])
        assert np.isfinite(r["loss_after"]) and r["loss_after"] <= r["loss_before"] + 1e-15
    return np.abs(np.array(err))


def test_adapts_to_payload(pretrained, stream20: Transitions) -> None:
    """With the default [online] settings, the one-step RMSE on the 20 kg data over updates
    26..100 is at least 4x lower than that of the frozen model on the same samples."""
    frozen = _prequential(OnlineLearner(pretrained, OnlineConfig(enabled=False)), stream20)
    online = _prequential(OnlineLearner(pretrained, OnlineConfig()), stream20)
    rms = lambda e: float(np.sqrt((e[25:100] ** 2).mean()))  # noqa: E731
    assert rms(online) < 0.25 * rms(frozen), (rms(online), rms(frozen))
    # and the 20 kg payload really is a change the offline model does not know
    assert rms(frozen) > np.radians(5.0)


def test_guard_never_emits_nan(pretrained, stream20: Transitions) -> None:
    L = OnlineLearner(pretrained, OnlineConfig(learning_rate=50.0, steps_per_update=3))
    for i in range(30):
        r = L.update(
            stream20.q[i], stream20.dq[i], stream20.V[i], stream20.q_next[i], stream20.dq_next[i]
        )
        assert r["loss_after"] <= r["loss_before"]
        assert np.isfinite(L.params.flat()).all()
    assert L.n_rejected > 0
    q, dq = L.predictor.rollout(stream20.q[0], stream20.dq[0], stream20.V[:5])
    assert np.isfinite(q).all() and np.isfinite(dq).all()


def test_replay_and_lm_and_reset(pretrained, stream20: Transitions) -> None:
    replay, _ = collect_transitions(small_workflow(episodes=1, steps=60), seed=3)
    for cfg in (
        OnlineConfig(replay=16),
        OnlineConfig(method="lm", learning_rate=0.5, steps_per_update=1),
    ):
        L = OnlineLearner(pretrained, cfg, replay=replay, seed=1)
        err = _prequential(L, stream20.select(np.arange(60)))
        assert np.sqrt((err[30:] ** 2).mean()) < np.sqrt((err[:5] ** 2).mean())
        L.reset()
        np.testing.assert_array_equal(L.params.flat(), pretrained.params().flat())


def test_loss_gradient_matches_jacobian(pretrained, rng: np.random.Generator) -> None:
    p = pretrained.params()
    x, t = rng.normal(size=(4, 11, 9)), rng.normal(size=(4, 11, 1))
    loss, g = p.loss_grad(x, t)
    y, J = p.jacobian(x)
    np.testing.assert_allclose(loss, ((y - t) ** 2).mean(axis=(1, 2)), rtol=1e-12)
    g_ref = 2.0 / 11 * np.einsum("inop,ino->ip", J, y - t)
    np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-14)


def test_output_layer_only_keeps_hidden_weights(pretrained, stream20: Transitions) -> None:
    cfg = OnlineConfig(
        method="lm", learning_rate=1.0, steps_per_update=1, window=10, layers="output"
    )
    L = OnlineLearner(pretrained, cfg)
    err = _prequential(L, stream20.select(np.arange(60)))
    p0, p1 = pretrained.params(), L.params
    for li in range(len(p0.weights) - 1):
        np.testing.assert_array_equal(p1.weights[li], p0.weights[li])
        np.testing.assert_array_equal(p1.biases[li], p0.biases[li])
    assert not np.array_equal(p1.weights[-1], p0.weights[-1])
    assert np.sqrt((err[30:] ** 2).mean()) < np.sqrt((err[:5] ** 2).mean())


def _stream(tr: Transitions, learner: OnlineLearner) -> list[dict]:
    return [
        learner.update(tr.q[i], tr.dq[i], tr.V[i], tr.q_next[i], tr.dq_next[i])
        for i in range(len(tr))
    ]


def test_change_detection_triggers_on_payload_step_only(pretrained, stream20: Transitions) -> None:
    """Payload-0 samples then 20 kg samples: the detector fires once, on the first 20 kg
    sample, restarts the window there and never fires on the payload-0 part."""
    nominal, _ = collect_transitions(small_workflow(episodes=1, steps=60), seed=5)
    L = OnlineLearner(pretrained, OnlineConfig())
    res = _stream(nominal, L)
    assert not any(r["change"] for r in res) and L.n_changes == 0
    res = _stream(stream20.select(np.arange(20)), L)
    assert res[0]["change"] and L.n_changes == 1
    assert not any(r["change"] for r in res[1:])
    assert L._n == 20  # the window holds only post-change samples
    assert np.isfinite(L.params.flat()).all()
    # the boost (Gauss-Newton on the output layer) fits the post-change window better
    assert res[-1]["loss_after"] < 0.5 * res[1]["loss_before"]


def test_change_detection_off_and_guard_tolerance(pretrained, stream20: Transitions) -> None:
    L = OnlineLearner(pretrained, OnlineConfig(change_factor=0.0))
    assert not any(r["change"] for r in _stream(stream20.select(np.arange(10)), L))
    L = OnlineLearner(pretrained, OnlineConfig(guard_tolerance=0.5, learning_rate=50.0))
    for r in _stream(stream20.select(np.arange(10)), L):
        assert r["loss_after"] <= 1.5 * r["loss_before"] + 1e-15
    assert np.isfinite(L.params.flat()).all()


def test_bias_layer_only_changes_output_bias(pretrained, stream20: Transitions) -> None:
    cfg = OnlineConfig(
        method="lm",
        learning_rate=1.0,
        steps_per_update=1,
        window=2,
        layers="bias",
        change_factor=0.0,
    )
    L = OnlineLearner(pretrained, cfg)
    err = _prequential(L, stream20.select(np.arange(40)))
    p0, p1 = pretrained.params(), L.params
    np.testing.assert_array_equal(
        p1.flat()[:, : -p0.biases[-1].shape[1]], p0.flat()[:, : -p0.biases[-1].shape[1]]
    )
    assert not np.array_equal(p1.biases[-1], p0.biases[-1])
    assert np.sqrt((err[10:] ** 2).mean()) < np.sqrt((err[:1] ** 2).mean())


@pytest.mark.parametrize(
    ("lr", "steps", "guard"),
    # 2.2 x 1: the step overshoots, the guard's first halving accepts it; 2.6 x 2: the
    # guard rejects every update
    [(0.7, 2, False), (2.2, 1, True), (2.6, 2, True)],
)
def test_bias_step_equals_the_general_gauss_newton_step(
    pretrained, stream20: Transitions, lr: float, steps: int, guard: bool
) -> None:
    """The bias rule's closed form (no forward passes; only the output bias refolded in
    the predictor) against the general Gauss-Newton loop on the same columns."""
    cfg = OnlineConfig(
        method="lm",
        layers="bias",
        window=3,
        learning_rate=lr,
        steps_per_update=steps,
        damping=1e-3,
        change_factor=0.0,
        guard=guard,
        guard_tolerance=0.0,
    )
    fast, general = OnlineLearner(pretrained, cfg), OnlineLearner(pretrained, cfg)
    general._cols_bias = general._cols_bias.copy()  # not the same object: takes the general path
    for i in range(6):
        args = (
            stream20.q[i],
            stream20.dq[i],
            stream20.V[i],
            stream20.q_next[i],
            stream20.dq_next[i],
        )
        ra, rb = fast.update(*args), general.update(*args)
        assert ra["accepted"] == rb["accepted"]
        assert ra["loss_after"] == pytest.approx(rb["loss_after"], rel=1e-10, abs=1e-15)
    assert fast.n_rejected == general.n_rejected == (6 if lr == 2.6 else 0)
    np.testing.assert_allclose(fast.params.flat(), general.params.flat(), rtol=1e-12, atol=1e-14)
    # the predictor (output bias refolded alone) predicts as one folded from scratch
    for i in range(6, 9):
        qa, dqa = fast.predictor.step(stream20.q[i], stream20.dq[i], stream20.V[i])
        qb, dqb = general.predictor.step(stream20.q[i], stream20.dq[i], stream20.V[i])
        np.testing.assert_allclose(qa, qb, rtol=0, atol=1e-12)
        np.testing.assert_allclose(dqa, dqb, rtol=0, atol=1e-10)


@pytest.mark.parametrize("layout", ["paper", "all_voltages"])
@pytest.mark.parametrize("increment,velocity", [(True, False), (True, True), (False, True)])
def test_window_samples_are_the_nets_normalised_inputs_and_targets(
    layout: str, increment: bool, velocity: bool
) -> None:
    """The learner's sample bookkeeping gives what NetParams.inputs/targets give."""
    from dataclasses import replace

    from nmpc.controller.model import NeuralModel
    from nmpc.workflows.schema import ModelConfig

    rng = np.random.default_rng(3)
    p = NeuralModel(ModelConfig(inputs=layout, predict_velocity=velocity), 0.1).params()
    p = replace(
        p,
        increment=increment,
        x_mean=rng.normal(size=p.x_mean.shape),
        x_std=rng.uniform(0.5, 2.0, p.x_std.shape),
        y_mean=rng.normal(size=p.y_mean.shape),
        y_std=rng.uniform(0.5, 2.0, p.y_std.shape),
    )
    lr = OnlineLearner(p, OnlineConfig(window=5))
    q, dq, V, qn, dqn = rng.normal(size=(5, 4))
    lr.update(q, dq, V, qn, dqn)
    x, t = lr._window()
    np.testing.assert_allclose(x[:, 0], p.inputs(q, dq, V)[:, 0], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(t[:, 0], p.targets(q, dq, qn, dqn)[:, 0], rtol=1e-14, atol=1e-14)
