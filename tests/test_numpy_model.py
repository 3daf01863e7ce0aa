"""The model without torch (``nmpc.controller.numpy_model``) against torch itself: the
initial weights of ``NeuralModel`` after ``torch.manual_seed``, bit for bit; the artefact's
files, byte for byte; and ``nmpc train`` with the numpy trainers not importing torch."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _model_data import make_dataset, small_workflow
from safetensors.torch import save_file

from nmpc.controller.model import NeuralModel, load_model
from nmpc.controller.numpy_model import initial_params, save_params, stored_params
from nmpc.workflows.schema import ModelConfig

ARCHS = [
    ModelConfig(),
    ModelConfig(inputs="all_voltages"),
    ModelConfig(predict_velocity=True, hidden=(16,)),
    ModelConfig(hidden=(12, 8), increment_target=False),
    ModelConfig(context=2, hidden=(12,)),
]


def _stats(rng: np.random.Generator, cfg: ModelConfig):
    n_in = 12 if cfg.inputs == "all_voltages" else 9
    no = 2 if cfg.predict_velocity else 1
    return (
        rng.normal(size=(4, n_in)),
        rng.uniform(0.5, 2.0, (4, n_in)),
        rng.normal(size=(4, no)),
        rng.uniform(0.5, 2.0, (4, no)),
    )


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("cfg", ARCHS, ids=lambda c: f"{c.inputs}-{c.hidden}-ctx{c.context}")
@pytest.mark.parametrize("seed", [0, 1, 12345, 2**32 - 1, 2**32 + 5])
def test_initial_weights_are_torchs_bit_for_bit(cfg: ModelConfig, seed: int) -> None:
    st = _stats(np.random.default_rng(seed % 97), cfg)
    torch.manual_seed(seed)
    want = NeuralModel(cfg, 0.1, *st).params()
    got = initial_params(cfg, 0.1, *st, seed=seed)
    assert _same(got.weights, want.weights) and _same(got.biases, want.biases)
    for name in ("x_mean", "x_std", "y_mean", "y_std"):
        assert np.array_equal(getattr(got, name), getattr(want, name))
    assert (got.layout, got.increment, got.predict_velocity) == (
        want.layout,
        want.increment,
        want.predict_velocity,
    )
    if cfg.context:
        assert want.context_weights is not None and want.context_map is not None
        assert np.array_equal(got.context_weights, want.context_weights)
        assert np.array_equal(got.context_map, want.context_map)
    # and the next draws differ: the stream moved on as torch's did
    assert not _same(initial_params(cfg, 0.1, *st, seed=seed + 1).weights, got.weights)


@pytest.mark.parametrize("cfg", ARCHS, ids=lambda c: f"{c.inputs}-{c.hidden}-ctx{c.context}")
def test_saved_files_are_the_torch_models(cfg: ModelConfig, tmp_path: Path) -> None:
    """``save_params`` writes the bytes torch's ``save_file`` writes for the model's state
    dict, and ``load_model`` reads back the same nets."""
    rng = np.random.default_rng(3)
    p = initial_params(cfg, 0.1, *_stats(rng, cfg), seed=3)
    p = p.with_flat(p.flat() + rng.normal(0, 0.1, p.flat().shape))  # trained-like weights
    if cfg.context:
        assert p.context_weights is not None
        p = p.with_context(rng.normal(size=(4, cfg.context)))  # stored at the context 0
        p = type(p)(**{**p.__dict__, "context_weights": rng.normal(size=p.context_weights.shape)})
    save_params(p, cfg, tmp_path / "m", meta={"note": "x"})
    model = NeuralModel(cfg, 0.1, p.x_mean, p.x_std, p.y_mean, p.y_std)
    model.load_params(p)
    save_file(
        {k: v.detach().contiguous() for k, v in model.state_dict().items()},
        str(tmp_path / "torch.safetensors"),
    )
    assert (tmp_path / "m" / "weights.safetensors").read_bytes() == (
        tmp_path / "torch.safetensors"
    ).read_bytes()
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["note"] == "x" and doc["normalisation"]["x_std"] == p.x_std.tolist()
    back = load_model(tmp_path / "m").params()
    s = stored_params(p)
    assert _same(back.weights, s.weights) and _same(back.biases, s.biases)
    if cfg.context:
        assert np.array_equal(back.context_weights, s.context_weights)


def test_numpy_training_does_not_import_torch(tmp_path: Path) -> None:
    """``nmpc train`` with ``lm`` never imports torch, and gives the model that the same
    training through ``NeuralModel`` (torch's initial weights) gives."""
    ds = make_dataset(tmp_path / "d.parquet", episodes=6, steps=80)
    wf = small_workflow(max_epochs=5)
    wf_file = tmp_path / "wf.json"
    wf_file.write_text(json.dumps(wf.to_dict()))
    code = (
        "import json, sys\n"
        "from nmpc.workflows.schema import parse_workflow\n"
        "from nmpc.controller.train import train\n"
        f"wf = parse_workflow(json.loads(open({str(wf_file)!r}).read()))\n"
        f"train({str(ds)!r}, wf, {str(tmp_path / 'm')!r}, quiet=True)\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
    from nmpc.controller.train import fit, fit_normalisation, load_transitions, split_by_episode

    tr, _, _ = load_transitions(ds)
    m_tr, m_va = split_by_episode(tr, wf.train.val_fraction, wf.seed)
    torch.manual_seed(wf.seed)
    model = NeuralModel(wf.model, wf.Ts, *fit_normalisation(tr.select(m_tr), wf.model))
    fit(model, tr.select(m_tr), tr.select(m_va), wf.train, seed=wf.seed)
    got = load_model(tmp_path / "m").params()
    want = model.params()
    assert _same(got.weights, want.weights) and _same(got.biases, want.biases)


def test_a_neuro_run_loads_its_model_without_torch(tmp_path: Path) -> None:
    """``nmpc simulate``'s set-up reads the model with numpy (``load_params``): the same
    nets as ``load_model``, and torch is never imported."""
    from nmpc.controller.numpy_model import load_params
    from nmpc.workflows.schema import builtin_workflow

    wf = builtin_workflow("fast")
    rng = np.random.default_rng(0)
    p = initial_params(wf.model, wf.Ts, *_stats(rng, wf.model), seed=4)
    save_params(p, wf.model, tmp_path / "m")
    got, cfg = load_params(tmp_path / "m", wf)
    want = load_model(tmp_path / "m", wf).params()
    assert cfg == wf.model
    assert _same(got.weights, want.weights) and _same(got.biases, want.biases)
    code = (
        "import sys\n"
        "from nmpc.workflows.schema import builtin_workflow\n"
        "from nmpc.controller.closed_loop import preflight, make_controller\n"
        "wf = builtin_workflow('fast')\n"
        f"s = preflight(wf, {str(tmp_path / 'm')!r}, 'nominal', 'neuro', {str(tmp_path / 'r.mcap')!r})\n"
        "class P: fmu_path = None\n"
        "ctrl, sha = make_controller(s, wf, P(), 0, 1.0)\n"
        "r = ctrl.step(0.0, s.q0, s.q0 * 0)\n"
        "assert not r.fallback\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
