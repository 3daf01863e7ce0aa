"""Offline training on a small dataset from `nmpc collect` (paper workflow, cut down), and `nmpc train`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from _model_data import make_dataset, small_workflow
from typer.testing import CliRunner

from nmpc.cli.main import app
from nmpc.controller.model import load_model, read_model_meta
from nmpc.controller.train import train
from nmpc.workflows.schema import TrainConfig

torch.set_num_threads(1)
runner = CliRunner()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "small.parquet")


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train(
        dataset, small_workflow(), tmp_path_factory.mktemp("m") / "model", seed=3, quiet=True
    )


def test_training_beats_trivial_baselines(trained: Path) -> None:
    meta = read_model_meta(trained)
    for key in ("one_step_rmse", "5_step_rmse"):
        r = {k: np.asarray(v) for k, v in meta["metrics"][key].items()}
        assert r["model"].shape == (4,)
        # at least 10x better than "q stays put" and "q moves with the last velocity", every joint
        assert np.all(r["model"] < 0.1 * r["hold"]), (key, r)
        assert np.all(r["model"] < 0.1 * r["velocity"]), (key, r)
    # held-out episodes really are held out
    assert (
        meta["dataset"]["val_rows"] > 0
        and meta["dataset"]["train_rows"] > meta["dataset"]["val_rows"]
    )
    assert meta["seed"] == 3 and len(meta["dataset"]["sha256"]) == 64


def test_metrics_recomputed_from_loaded_model(trained: Path, dataset: Path) -> None:
    """The recorded one-step RMSE equals an independent torch evaluation on the held-out episodes."""
    from nmpc.data.dataset import read_dataset

    meta = read_model_meta(trained)
    m = load_model(trained, small_workflow())
    tr = read_dataset(dataset).transitions()
    val = tr.select(np.isin(tr.episode, meta["dataset"]["val_episodes"]))
    with torch.no_grad():
        qn, _ = m(torch.as_tensor(val.q), torch.as_tensor(val.dq), torch.as_tensor(val.V))
    rmse = np.sqrt(((qn.numpy() - val.q_next) ** 2).mean(axis=0))
    np.testing.assert_allclose(meta["metrics"]["one_step_rmse"]["model"], rmse, rtol=1e-9)


@pytest.mark.parametrize("opt", ["adam", "lbfgs"])
def test_torch_optimisers_learn(opt: str, dataset: Path, tmp_path: Path) -> None:
    wf = small_workflow(max_epochs=8)
    wf = wf.model_copy(
        update={"train": wf.train.model_copy(update={"optimizer": opt, "batch_size": 64})}
    )
    meta = read_model_meta(train(dataset, wf, tmp_path / opt, quiet=True))
    r = meta["metrics"]["one_step_rmse"]
    assert np.all(np.asarray(r["model"]) < 0.5 * np.asarray(r["hold"]))
    assert meta["history"]["val_loss"][-1] < meta["history"]["val_loss"][0]


def test_training_is_deterministic(dataset: Path, tmp_path: Path) -> None:
    wf = small_workflow(max_epochs=3)
    a = read_model_meta(train(dataset, wf, tmp_path / "a", seed=5, quiet=True))
    b = read_model_meta(train(dataset, wf, tmp_path / "b", seed=5, quiet=True))
    assert a["metrics"] == b["metrics"]


def test_cli_train_writes_model_and_refuses_overwrite(dataset: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "wf.toml"
    cfg.write_text('extends = "paper"\n[train]\nmax_epochs = 2\n', encoding="utf-8")
    out = tmp_path / "models" / "m"
    r = runner.invoke(app, ["train", str(cfg), str(dataset), "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    assert (out / "model.json").is_file() and (out / "weights.safetensors").is_file()
    r = runner.invoke(app, ["train", str(cfg), str(dataset), "--out", str(out), "--quiet"])
    assert r.exit_code == 2 and "exists" in r.stderr and "--force" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = runner.invoke(app, ["train", str(cfg), str(dataset), "--out", str(out), "--force"])
    assert r.exit_code == 0, r.output
    # the RMSE table: units, one column per joint, both horizons, the baselines explained
    assert "RMSE [deg]" in r.stdout
    assert all(f"q{j} [deg]" in r.stdout for j in range(1, 5))
    assert "1-step" in r.stdout and "5-step" in r.stdout and "hold:" in r.stdout
    assert r.stdout.strip().splitlines()[-1] == str(out)


def _write_table(path: Path, table: pa.Table) -> Path:
    pq.write_table(table, path)
    return path


def test_cli_bad_datasets(dataset: Path, tmp_path: Path) -> None:
    table = pq.read_table(dataset)
    cases = {
        "missing": (tmp_path / "nope.parquet", "not found"),
        "empty": (_write_table(tmp_path / "empty.parquet", table.slice(0, 0)), "no rows"),
        "columns": (
            _write_table(tmp_path / "cols.parquet", table.drop_columns(["dq3"])),
            "missing ['dq3']",
        ),
        "garbage": (tmp_path / "junk.parquet", "Parquet"),
    }
    cases["garbage"][0].write_bytes(b"not a parquet file at all")
    for name, (path, msg) in cases.items():
        r = runner.invoke(
            app, ["train", "paper", str(path), "--out", str(tmp_path / f"m_{name}"), "--quiet"]
        )
        assert r.exit_code == 2, (name, r.output)
        assert r.stderr.startswith("error: ") and msg in r.stderr, (name, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1
        assert not (tmp_path / f"m_{name}").exists()


def test_nan_rows_are_dropped_with_count(dataset: Path, tmp_path: Path) -> None:
    table = pq.read_table(dataset)
    q2 = table.column("q2").to_numpy().copy()
    q2[[3, 10, 11]] = np.nan
    bad = _write_table(
        tmp_path / "nan.parquet",
        table.set_column(
            table.schema.get_field_index("q2"), table.schema.field("q2"), pa.array(q2)
        ),
    )
    cfg = tmp_path / "wf.toml"
    cfg.write_text('extends = "paper"\n[train]\nmax_epochs = 1\n', encoding="utf-8")
    out = tmp_path / "m"
    r = runner.invoke(app, ["train", str(cfg), str(bad), "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "dropped 3 of" in r.stderr
    meta = json.loads((out / "model.json").read_text())
    assert meta["dataset"]["dropped_nonfinite_rows"] == 3
    assert meta["dataset"]["train_rows"] + meta["dataset"]["val_rows"] == table.num_rows - 3


def _lm_variant(max_epochs: int = 40, **upd: object) -> object:
    wf = small_workflow(max_epochs=max_epochs)
    return wf.model_copy(update={"train": wf.train.model_copy(update=upd)})


def test_geodesic_acceleration_is_the_second_directional_derivative() -> None:
    """`_geodesic`'s r_vv equals the residuals' second derivative along the step from torch
    autograd (an independent oracle), so its acceleration is A^-1 J^T r_vv exactly."""
    from nmpc.controller import train as T
    from nmpc.controller.model import NeuralModel
    from nmpc.workflows.schema import ModelConfig

    rng = np.random.default_rng(0)
    model = NeuralModel(ModelConfig(hidden=[6]), Ts=0.5)
    p = model.params()
    theta = p.flat()
    x = rng.normal(size=(4, 50, p.weights[0].shape[2]))
    t = rng.normal(size=(4, 50, 1))
    d = T._Data(x, t)
    v = 0.05 * rng.normal(size=theta.shape)
    y, J = p.jacobian(x)
    J = J.reshape(4, 50, -1)
    e = (y - t).reshape(4, 50)
    A = J.transpose(0, 2, 1) @ J + 1e-2 * np.eye(theta.shape[1])
    step, keep = T._geodesic(p, d, theta, J, e, A, v, alpha=1e9, h=1e-4)

    def resid(th: torch.Tensor) -> torch.Tensor:
        out = []
        for i in range(4):
            q = p.with_flat(np.zeros_like(theta))  # shapes only
            o, a = 0, torch.as_tensor(x[i])
            for li, (w, b) in enumerate(zip(q.weights, q.biases, strict=True)):
                nw = w.shape[1] * w.shape[2]
                W = th[i, o : o + nw].reshape(w.shape[1], w.shape[2])
                o += nw
                a = a @ W.T + th[i, o : o + b.shape[1]]
                o += b.shape[1]
                if li < len(q.weights) - 1:
                    a = torch.tanh(a)
            out.append(a[:, 0] - torch.as_tensor(t[i, :, 0]))
        return torch.stack(out)

    th0, vt = torch.as_tensor(theta), torch.as_tensor(v)
    first = lambda th: torch.func.jvp(resid, (th,), (vt,))[1]  # noqa: E731
    r_vv = torch.func.jvp(first, (th0,), (vt,))[1].numpy()
    a_ref = np.linalg.solve(A, -(J.transpose(0, 2, 1) @ r_vv[..., None]))[..., 0]
    # the difference quotient is exact to O(h): 1e-3 of the acceleration's size
    np.testing.assert_allclose(step - v, 0.5 * a_ref, rtol=0, atol=1e-3 * np.abs(0.5 * a_ref).max())
    assert keep.all()
    # the acceptance test: a tiny alpha rejects every net's step
    assert not T._geodesic(p, d, theta, J, e, A, v, alpha=1e-12)[1].any()


@pytest.mark.parametrize(
    "upd",
    [
        {"lm_float32": False},
        {"lm_geodesic": True},
        {"lm_float32": False, "lm_geodesic": True},
    ],
)
def test_lm_variants_reach_the_default_accuracy(
    upd: dict[str, bool | str], trained: Path, dataset: Path, tmp_path: Path
) -> None:
    """Double precision throughout and the geodesic acceleration train to the held-out
    accuracy of the default LM (single-precision tables; within 10 %, the issue's
    tolerance) in the same epochs, and stay deterministic."""
    ref = read_model_meta(trained)
    wf = _lm_variant(**upd)
    a = read_model_meta(train(dataset, wf, tmp_path / "a", seed=3, quiet=True))
    b = read_model_meta(train(dataset, wf, tmp_path / "b", seed=3, quiet=True))
    assert a["metrics"] == b["metrics"]
    r, r0 = (np.asarray(m["metrics"]["one_step_rmse"]["model"]) for m in (a, ref))
    assert np.all(r <= 1.1 * r0), (r, r0)
    assert a["train_config"]["lm_float32"] == upd.get("lm_float32", True)


def test_lm_iteration_damping_schedules_and_trials_of_the_nets_still_trying() -> None:
    """``_lm_iteration`` on four quadratics ``|A_i theta - b_i|^2`` (J^T J and J^T e exact):
    a net whose first step lowers the loss is tried once and its damping divided by the
    schedule's divisor; a net whose steps fail until the damping is large enough has its
    damping multiplied by the factor on each failure; only the nets still trying are
    evaluated."""
    from nmpc.controller import train as T

    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 12, 3))
    b = rng.normal(size=(4, 12))
    theta = np.zeros((4, 3))
    calls: list[list[int]] = []

    def loss_of(th: np.ndarray, nets: np.ndarray) -> np.ndarray:
        calls.append(nets.tolist())
        r = np.einsum("kij,kj->ki", A[nets], th) - b[nets]
        # net 3's loss is wrong (larger) for any step longer than 0.05: damping must grow
        big = (np.linalg.norm(th, axis=1) > 0.05) & (nets == 3)
        return (r**2).sum(axis=1) + np.where(big, 1e6, 0.0)

    loss0 = (b**2).sum(axis=1)
    JtJ = 2.0 * np.einsum("kij,kil->kjl", A, A)
    g = -2.0 * np.einsum("kij,ki->kj", A, b)
    for factors in ((10.0, 10.0), (3.0, 2.0)):
        calls.clear()
        mu0 = np.full(4, 1e-3)
        th, mu, loss, improved = T._lm_iteration(
            theta, mu0, loss0, JtJ, g, loss_of, factors=factors
        )
        assert improved.all() and np.all(loss < loss0)
        np.testing.assert_allclose(mu[:3], 1e-3 / factors[0])
        fails = len(calls) - 1  # net 3's failed trials
        assert fails >= 1
        np.testing.assert_allclose(mu[3], 1e-3 * factors[1] ** fails / factors[0])
        assert calls[0] == [0, 1, 2, 3] and all(c == [3] for c in calls[1:])
    assert T._lm_factors(TrainConfig(lm_damping="delayed")) == (3.0, 2.0)
    assert T._lm_factors(TrainConfig()) == (10.0, 10.0)


def test_plateau_stops_training_early(dataset: Path, tmp_path: Path) -> None:
    """With ``plateau`` the run ends once the best validation loss falls by less than that
    fraction over ``patience`` epochs; without it the same run goes on to max_epochs."""
    wf = _lm_variant(max_epochs=60, patience=5, plateau=0.2)
    h = read_model_meta(train(dataset, wf, tmp_path / "p", seed=3, quiet=True))["history"]
    assert h["stopped_early"] and h["epochs"] < 60
    best = np.minimum.accumulate(h["val_loss"])
    e = h["epochs"]
    assert best[e - 5] - best[e] < 0.2 * best[e - 5]  # the stop's own condition held
    assert all(best[k - 5] - best[k] >= 0.2 * best[k - 5] for k in range(5, e))  # not before
