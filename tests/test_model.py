"""Model artefact: save/load round trip, refusal of foreign models, workflow compatibility."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nmpc import NmpcError
from nmpc.controller.model import NeuralModel, load_model, save_model
from nmpc.workflows.schema import ModelConfig, builtin_workflow

torch.set_num_threads(1)


def _model(cfg: ModelConfig = ModelConfig(), Ts: float = 0.5) -> NeuralModel:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    no = 2 if cfg.predict_velocity else 1
    ni = 12 if cfg.inputs == "all_voltages" else 9
    return NeuralModel(
        cfg,
        Ts,
        rng.normal(size=(4, ni)),
        rng.uniform(0.5, 2, (4, ni)),
        rng.normal(size=(4, no)) * 0.1,
        rng.uniform(0.1, 1, (4, no)),
    )


@pytest.mark.parametrize(
    "cfg",
    [
        ModelConfig(),
        ModelConfig(hidden=(6, 4), predict_velocity=True),
        ModelConfig(inputs="all_voltages", predict_velocity=True),
    ],
)
def test_round_trip_gives_identical_predictions(
    cfg: ModelConfig, tmp_path: Path, rng: np.random.Generator
) -> None:
    m = _model(cfg)
    out = save_model(m, tmp_path / "m", {"note": "x"})
    m2 = load_model(out)
    q, dq, V = rng.normal(size=(20, 4)), rng.normal(size=(20, 4)), rng.uniform(-24, 24, (20, 4))
    with torch.no_grad():
        a = m(*(torch.as_tensor(z) for z in (q, dq, V)))
        b = m2(*(torch.as_tensor(z) for z in (q, dq, V)))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    np.testing.assert_array_equal(
        m.predictor().rollout(q[0], dq[0], V[:5])[0], m2.predictor().rollout(q[0], dq[0], V[:5])[0]
    )
    doc = json.loads((out / "model.json").read_text())
    assert doc["note"] == "x"
    assert doc["inputs"] == cfg.inputs and len(doc["input_layout"]) == m.n_in
    assert m2.cfg == cfg


def test_model_json_without_layout_is_the_paper_layout(tmp_path: Path) -> None:
    """Artefacts written before ``[model] inputs`` existed have neither key."""
    out = save_model(_model(), tmp_path / "m")
    doc = json.loads((out / "model.json").read_text())
    assert doc.pop("input_layout")[0] == "V_i"
    del doc["inputs"]
    (out / "model.json").write_text(json.dumps(doc))
    m = load_model(out)
    assert m.cfg.inputs == "paper" and m.n_in == 9
    wf = builtin_workflow("paper")
    m.check_compatible(wf)
    wf12 = wf.model_copy(update={"model": wf.model.model_copy(update={"inputs": "all_voltages"})})
    with pytest.raises(NmpcError, match="inputs"):
        m.check_compatible(wf12)


def test_contradictory_layout_keys_are_refused(tmp_path: Path) -> None:
    out = save_model(_model(), tmp_path / "m")
    doc = json.loads((out / "model.json").read_text())
    doc["inputs"] = "all_voltages"
    (out / "model.json").write_text(json.dumps(doc))
    with pytest.raises(NmpcError, match="contradict") as ei:
        load_model(out)
    assert "\n" not in str(ei.value)


def test_existing_output_needs_force(tmp_path: Path) -> None:
    save_model(_model(), tmp_path / "m")
    with pytest.raises(NmpcError, match="--force"):
        save_model(_model(), tmp_path / "m")
    save_model(_model(), tmp_path / "m", force=True)


@pytest.mark.parametrize(
    "key,value,msg",
    [
        ("n_joints", 6, "6 joints"),
        ("input_layout", ["q1", "q2"], "input layout"),
        ("format", 99, "format"),
    ],
)
def test_foreign_model_is_refused(key: str, value: object, msg: str, tmp_path: Path) -> None:
    out = save_model(_model(), tmp_path / "m")
    doc = json.loads((out / "model.json").read_text())
    doc[key] = value
    (out / "model.json").write_text(json.dumps(doc))
    with pytest.raises(NmpcError, match=msg) as ei:
        load_model(out)
    assert "\n" not in str(ei.value)


def test_weights_that_do_not_fit_are_refused(tmp_path: Path) -> None:
    out = save_model(_model(), tmp_path / "m")
    doc = json.loads((out / "model.json").read_text())
    doc["hidden"] = [12]
    (out / "model.json").write_text(json.dumps(doc))
    with pytest.raises(NmpcError, match="do not match"):
        load_model(out)


def test_not_a_model_dir(tmp_path: Path) -> None:
    with pytest.raises(NmpcError, match="not a model directory"):
        load_model(tmp_path)


def test_check_compatible() -> None:
    wf = builtin_workflow("paper")
    _model(Ts=wf.Ts).check_compatible(wf)
    with pytest.raises(NmpcError, match="Ts"):
        _model(Ts=0.1).check_compatible(wf)
    with pytest.raises(NmpcError, match="hidden"):
        _model(ModelConfig(hidden=(20,)), Ts=wf.Ts).check_compatible(wf)


def test_onnx_export_or_clear_error(tmp_path: Path) -> None:
    try:
        import onnx  # noqa: F401
    except ImportError:
        with pytest.raises(NmpcError, match="onnx"):
            save_model(_model(), tmp_path / "m", onnx=True)
        assert not (tmp_path / "m").exists()
    else:
        out = save_model(_model(), tmp_path / "m", onnx=True)
        assert (out / "model.onnx").stat().st_size > 0


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_files_get_the_umask_mode(umask: int, tmp_path: Path) -> None:
    """safetensors writes 0600 by itself; the model's files follow the umask like any other."""
    import os

    old = os.umask(umask)
    try:
        out = save_model(_model(ModelConfig()), tmp_path / "m", {})
    finally:
        os.umask(old)
    for f in ("weights.safetensors", "model.json"):
        assert (out / f).stat().st_mode & 0o777 == 0o666 & ~umask, f


@pytest.mark.parametrize(
    "cfg",
    [ModelConfig(inputs="all_voltages"), ModelConfig(inputs="all_voltages", predict_velocity=True)],
)
def test_onnx_graph_equals_torch(
    cfg: ModelConfig, tmp_path: Path, rng: np.random.Generator
) -> None:
    ort = pytest.importorskip("onnxruntime")
    m = _model(cfg)
    out = save_model(m, tmp_path / "m", onnx=True)
    x = rng.normal(size=(7, 4, m.n_in))
    sess = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
    (y,) = sess.run(None, {"x": x})
    with torch.no_grad():
        ref = m.forward_norm(torch.as_tensor(x)).numpy()
    assert y.shape == (7, 4, m.n_out)
    np.testing.assert_allclose(y, ref, atol=1e-12, rtol=0)
