"""`nmpc simulate`: the closed loop on the real FMU, its log, and the refusals before a run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from _model_data import make_dataset, small_workflow
from typer.testing import CliRunner

from nmpc import NmpcError
from nmpc.cli.main import app
from nmpc.controller.closed_loop import check_task, simulate, start_posture
from nmpc.controller.geometry import Arm, end_effector
from nmpc.controller.train import train
from nmpc.data.runlog import read_run
from nmpc.workflows.schema import builtin_workflow, parse_workflow

torch.set_num_threads(1)
runner = CliRunner()
SHORT = 3.0  # simulated seconds per test run


def _short(wf, duration=SHORT, event_t=None):
    scen = {"nominal": {"duration_s": duration}}
    if event_t is not None:
        scen["payload"] = {
            "duration_s": duration,
            "events": [{"t": event_t, "set": {"payload_mass": 20.0}}],
        }
    data = wf.to_dict()
    data["scenarios"] = scen
    data["simulate"]["scenarios"] = list(scen)
    gains = data["checks"]["min_learning_gain"]  # the checks of the scenarios kept
    data["checks"]["min_learning_gain"] = {k: v for k, v in gains.items() if k in scen}
    return parse_workflow(data)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    ds = make_dataset(tmp_path_factory.mktemp("d") / "ds.parquet", episodes=8, steps=80)
    return train(
        ds,
        small_workflow(max_epochs=15),
        tmp_path_factory.mktemp("m") / "model",
        seed=0,
        quiet=True,
    )


@pytest.fixture(scope="module")
def wf():
    return _short(builtin_workflow("paper"), event_t=1.0)


def test_start_posture_is_on_the_path_and_clear(wf):
    q0 = start_posture(wf)
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    assert np.linalg.norm(end_effector(q0, arm) - np.asarray(wf.path.waypoints[0])) < 1e-3
    check_task(wf, q0)  # does not raise


def test_run_logs_every_topic_at_its_rate(wf, model_dir, tmp_path):
    out = simulate(wf, model_dir, "payload", "neuro", tmp_path / "run.mcap", seed=1)
    log = read_run(out)
    assert not log.truncated
    n_ctrl = int(round(SHORT / wf.Ts))
    n_log = int(round(SHORT * wf.simulate.log_rate_hz)) + 1
    assert log.state.t.shape == (n_log,) and log.clearance.t.shape == (n_log,)
    assert np.allclose(np.diff(log.state.t), 1.0 / wf.simulate.log_rate_hz)
    assert log.control.t.shape == (n_ctrl,) and np.allclose(
        log.control.t, np.arange(n_ctrl) * wf.Ts
    )
    assert log.model_error.t.shape == (n_ctrl,)
    assert np.all(np.abs(log.control.V) <= wf.controller.V_max + 1e-9)
    # the payload arrives at t = 1 s in the plant log, and is logged as an event
    pm = log.state.payload_mass
    assert np.all(pm[log.state.t < 1.0 - 1e-9] == 0.0) and np.all(
        pm[log.state.t >= 1.0 - 1e-9] == 20.0
    )
    kinds = [e.kind for e in log.events]
    assert "parameter_change" in kinds
    meta = log.metadata
    assert meta["scenario"] == "payload" and meta["controller"] == "neuro"
    assert len(meta["fmu_sha256"]) == 64 and len(meta["model_sha256"]) == 64
    assert json.loads(meta["workflow"])["Ts"] == wf.Ts
    # the logged reference error is the distance of the measured ee to the moving reference
    ref_err = log.reference.tracking_error_m
    assert np.all(np.isfinite(ref_err)) and ref_err[0] < 1e-3


def test_same_seed_same_run(wf, model_dir, tmp_path):
    a = read_run(simulate(wf, model_dir, "nominal", "neuro", tmp_path / "a.mcap", seed=5))
    b = read_run(simulate(wf, model_dir, "nominal", "neuro", tmp_path / "b.mcap", seed=5))
    assert np.array_equal(a.control.V, b.control.V)
    assert np.array_equal(a.state.q, b.state.q)


def test_frozen_and_neuro_differ_only_by_learning(wf, model_dir, tmp_path):
    neuro = read_run(simulate(wf, model_dir, "nominal", "neuro", tmp_path / "n.mcap"))
    frozen = read_run(simulate(wf, model_dir, "nominal", "frozen", tmp_path / "f.mcap"))
    assert np.array_equal(neuro.control.V[0], frozen.control.V[0])  # same model before any update
    assert np.all(frozen.control.learn_time_s == 0.0)
    assert np.any(neuro.control.learn_time_s > 0.0)


def test_crash_leaves_a_readable_partial_log(wf, model_dir, tmp_path, monkeypatch):
    from nmpc.plant_fmu import plant as plant_mod

    real_step = plant_mod.Plant.step

    def failing(self, V, dt):
        if self.t > 1.5:
            raise RuntimeError("plant died")
        return real_step(self, V, dt)

    monkeypatch.setattr(plant_mod.Plant, "step", failing)
    with pytest.raises(RuntimeError, match="plant died"):
        simulate(wf, model_dir, "nominal", "frozen", tmp_path / "crash.mcap")
    assert not (tmp_path / "crash.mcap").exists()
    partial = tmp_path / "crash.partial.mcap"
    log = read_run(partial)
    assert 1.4 < log.state.t[-1] <= 1.52 + 1e-9  # the step after t = 1.5 s is the first to fail
    assert log.control.t.size >= 3


def test_a_controller_error_holds_the_voltages_and_the_run_goes_on(wf, tmp_path, monkeypatch):
    """A numerical failure inside a controller's step (here the Jacobian baseline's, a
    singular matrix from t = 1 s to 2 s) does not end the run: the last voltages are held,
    each such step is a logged fallback naming the error, and the run completes."""
    from nmpc.controller import baseline

    real_step = baseline.JacobianController.step

    def failing(self, t, q, dq):
        if 1.0 <= t < 2.0:
            raise np.linalg.LinAlgError("Singular matrix")
        return real_step(self, t, q, dq)

    monkeypatch.setattr(baseline.JacobianController, "step", failing)
    log = read_run(simulate(_short(wf, 3.0), None, "nominal", "jacobian", tmp_path / "j.mcap"))
    assert log.status == "complete"
    ev = [e for e in log.events if e.kind == "solver_fallback"]
    bad = (log.control.t >= 1.0) & (log.control.t < 2.0)
    assert len(ev) == int(bad.sum()) > 0
    assert all("LinAlgError: Singular matrix" in e.detail["solver_status"] for e in ev)
    i0 = int(np.flatnonzero(bad)[0])
    assert np.array_equal(log.control.V[bad], np.repeat(log.control.V[i0 - 1][None], bad.sum(), 0))
    assert np.isfinite(log.control.V).all()


def _invoke(*args):
    return runner.invoke(app, ["simulate", *map(str, args)])


def test_cli_runs_and_summarises(wf, model_dir, tmp_path):
    wf_file = tmp_path / "short.toml"
    wf_file.write_text(
        'extends = "paper"\n[scenarios.nominal]\nduration_s = 1.0\n[simulate]\nscenarios = ["nominal"]\n'
    )
    out = tmp_path / "cli.mcap"
    res = _invoke(wf_file, "--model", model_dir, "--controller", "frozen", "--out", out)
    assert res.exit_code == 0, res.output
    assert "RMS tracking error" in res.output and res.output.strip().endswith(str(out))
    res = _invoke(wf_file, "--model", model_dir, "--controller", "frozen", "--out", out)
    assert res.exit_code == 2 and "--force" in res.output


@pytest.mark.parametrize(
    "extra, args, message",
    [
        ("", ["--scenario", "nope"], "unknown scenario 'nope'"),
        ("", ["--controller", "magic"], "unknown controller 'magic'"),
        ("Ts = 0.25\n", [], "trained for Ts = 0.5 s"),
        ("[[obstacles]]\ncenter = [0.5, -0.3, 0.5]\nradius = 0.05\n", [], "the path passes"),
        ("[path]\nwaypoints = [[2.0, 0.0, 0.5], [0.5, 0.3, 0.5]]\n", [], "beyond the reach"),
        ("[simulate]\nq0_deg = [0, 0, 0, 0]\n", [], "from the first waypoint"),
    ],
)
def test_bad_input_is_refused_before_any_run(model_dir, tmp_path, extra, args, message):
    wf_file = tmp_path / "bad.toml"
    wf_file.write_text('extends = "paper"\n' + extra)
    out = tmp_path / "never.mcap"
    res = _invoke(wf_file, "--model", model_dir, "--out", out, *args)
    assert res.exit_code == 2, res.output
    assert message in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1
    assert not out.exists() and not (tmp_path / "never.partial.mcap").exists()


def test_start_posture_in_collision_is_refused(tmp_path):
    wf = builtin_workflow("paper")
    q0 = start_posture(wf)
    arm = Arm.from_config(wf.plant, wf.controller.link_radius)
    from nmpc.controller.geometry import link_points

    elbow = link_points(q0, arm)[1]
    data = wf.to_dict()
    data["obstacles"] = data["obstacles"] + [{"center": elbow.tolist(), "radius": 0.03}]
    data["simulate"]["q0_deg"] = np.rad2deg(q0).tolist()
    bad = parse_workflow(data)
    with pytest.raises(NmpcError, match="start posture .* collides"):
        check_task(bad, q0)


def test_the_late_oracle_learns_a_change_one_period_after_the_plant(wf, tmp_path):
    """``oracle_late``: up to the change (t = 1 s) it is the oracle; at the change it acts as
    the oracle on the unchanged plant (same state, old parameters), so it differs from the
    oracle, which knows the payload at once; its prediction made then misses the payload's
    fall, and from the next period on it predicts the real plant again."""
    late = read_run(simulate(wf, None, "payload", "oracle_late", tmp_path / "l.mcap"))
    oracle = read_run(simulate(wf, None, "payload", "oracle", tmp_path / "o.mcap"))
    blind = read_run(simulate(wf, None, "nominal", "oracle", tmp_path / "n.mcap"))
    t = late.control.t
    k0 = int(np.flatnonzero(t >= 1.0)[0])
    np.testing.assert_array_equal(late.control.V[:k0], oracle.control.V[:k0])
    np.testing.assert_allclose(late.control.V[k0], blind.control.V[k0], rtol=0, atol=1e-9)
    assert np.abs(late.control.V[k0] - oracle.control.V[k0]).max() > 0.5  # V
    me = late.model_error
    err = np.degrees(np.abs(me.predicted_q - me.measured_q).max(axis=1))
    at = {round(float(x), 6): e for x, e in zip(me.t, err, strict=True)}
    assert at[1.5] > 1.0  # deg: the prediction made at the change, with the old plant
    assert max(at[2.0], at[2.5]) < 1e-3  # deg: the real plant again
    assert at[1.0] < 1e-3
