"""Both input layouts with velocity-predicting nets, end to end on plant data: train, save
(with ONNX), load, online learning with every rule, the NMPC on the learner's predictor."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _model_data import make_dataset, small_workflow

from nmpc.controller import fastpred
from nmpc.controller.cost import NmpcCost
from nmpc.controller.geometry import Arm, Spheres, end_effector
from nmpc.controller.learner import OnlineLearner
from nmpc.controller.model import load_model
from nmpc.controller.nmpc import NMPC
from nmpc.controller.path import PolylinePath
from nmpc.controller.train import train
from nmpc.data.collect import collect_transitions
from nmpc.data.types import Transitions
from nmpc.workflows.schema import ControllerConfig, OnlineConfig

torch.set_num_threads(1)


def _wf(inputs: str, payload_kg: float = 0.0, episodes: int = 8):
    wf = small_workflow(payload_kg, episodes=episodes, steps=120, max_epochs=25)
    m = wf.model.model_copy(update={"inputs": inputs, "predict_velocity": True})
    return wf.model_copy(update={"model": m})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory):
    return make_dataset(tmp_path_factory.mktemp("e2e") / "d.parquet", episodes=8, steps=120)


@pytest.fixture(scope="module")
def stream20() -> Transitions:
    tr, _ = collect_transitions(_wf("paper", 20.0, episodes=1), seed=7)
    return tr


@pytest.fixture(scope="module", params=["paper", "all_voltages"])
def trained(request, dataset, tmp_path_factory: pytest.TempPathFactory):
    wf = _wf(request.param)
    out = tmp_path_factory.mktemp(f"m_{request.param}") / "model"
    onnx = True
    try:
        import onnx as _  # noqa: F401
    except ImportError:
        onnx = False
    train(dataset, wf, out, quiet=True, onnx=onnx)
    return wf, out, onnx


def test_trained_artefact_records_the_layout_and_beats_the_hold_baseline(trained) -> None:
    wf, out, _ = trained
    doc = json.loads((out / "model.json").read_text())
    assert doc["inputs"] == wf.model.inputs and doc["predict_velocity"] is True
    assert len(doc["input_layout"]) == (12 if wf.model.inputs == "all_voltages" else 9)
    m = load_model(out, wf)
    one = doc["metrics"]["one_step_rmse"]
    assert all(a < 0.5 * b for a, b in zip(one["model"], one["hold"], strict=True))
    assert m.n_out == 2


def test_onnx_graph_of_the_trained_model_equals_torch(trained, rng) -> None:
    wf, out, onnx = trained
    if not onnx:
        pytest.skip("onnx not installed")
    ort = pytest.importorskip("onnxruntime")
    m = load_model(out, wf)
    x = rng.normal(size=(5, 4, m.n_in))
    sess = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
    (y,) = sess.run(None, {"x": x})
    with torch.no_grad():
        np.testing.assert_allclose(y, m.forward_norm(torch.as_tensor(x)).numpy(), atol=1e-12)


def _prequential(learner: OnlineLearner, tr: Transitions) -> tuple[np.ndarray, np.ndarray]:
    eq, ed = [], []
    for i in range(len(tr)):
        qn, dqn = learner.predictor.step(tr.q[i], tr.dq[i], tr.V[i])
        eq.append(qn[0] - tr.q_next[i])
        ed.append(dqn[0] - tr.dq_next[i])
        learner.update(tr.q[i], tr.dq[i], tr.V[i], tr.q_next[i], tr.dq_next[i])
        assert all(np.isfinite(w).all() for w in learner.params.weights)
    return np.abs(np.array(eq)), np.abs(np.array(ed))


RULES = {
    "gd": OnlineConfig(),
    "lm": OnlineConfig(method="lm", layers="output", window=20),
    "rls": OnlineConfig(method="rls", forgetting=0.98, covariance_init=10.0),
    "ekf": OnlineConfig(method="ekf", covariance_init=0.1, measurement_noise=0.1),
}


@pytest.mark.parametrize("rule", list(RULES))
def test_every_rule_adapts_velocity_nets_to_the_payload(trained, stream20, rule: str) -> None:
    """On the 20 kg plant, the one-step RMSE of q and of dq over samples 26..120 is at least
    2x below the frozen nets' (the paper workflow's Ts = 0.5 s; nets trained at 0 kg)."""
    wf, out, _ = trained
    m = load_model(out, wf)
    fq, fd = _prequential(OnlineLearner(m, OnlineConfig(enabled=False)), stream20)
    oq, od = _prequential(OnlineLearner(m, RULES[rule]), stream20)
    rms = lambda e: float(np.sqrt((e[25:120] ** 2).mean()))  # noqa: E731
    assert rms(oq) < 0.5 * rms(fq), (rms(oq), rms(fq))
    assert rms(od) < 0.5 * rms(fd), (rms(od), rms(fd))


@pytest.mark.parametrize("rule", ["rls", "ekf"])
def test_nmpc_runs_on_the_adapting_predictor(trained, stream20, rule: str) -> None:
    wf, out, _ = trained
    m = load_model(out, wf)
    L = OnlineLearner(m, RULES[rule])
    for i in range(10):
        L.update(
            stream20.q[i], stream20.dq[i], stream20.V[i], stream20.q_next[i], stream20.dq_next[i]
        )
    cfg = ControllerConfig(Np=5, Nc=1)
    obs = Spheres(np.zeros((0, 3)), np.zeros(0))
    q, dq = stream20.q[10], stream20.dq[10]
    p0 = end_effector(q)
    path = PolylinePath([p0, p0 + np.array([0.0, 0.1, 0.0])], closed=False, lap_time_s=5.0)
    ctrl = NMPC(cfg, path, obs, L.predictor, wf.Ts)
    res = ctrl.step(0.0, q, dq)
    assert not res.fallback and np.all(np.abs(res.V) <= 24.0)
    # the NMPC's one-step prediction is the learner's model at the chosen input
    qn, _ = L.predictor.step(q, dq, res.V)
    np.testing.assert_allclose(res.predicted_q, qn[0], atol=1e-12)
    if fastpred._kernels() is not None:  # the compiled cost evaluation takes these nets
        assert NmpcCost(cfg, Arm(), obs).fused(L.predictor, 1) is not None
