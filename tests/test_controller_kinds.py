"""The one table of controller kinds, and the run set-up that preflight hands to simulate."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from _model_data import make_dataset, small_workflow

from nmpc import NmpcError
from nmpc.controller.closed_loop import controller_config, preflight
from nmpc.controller.kinds import CONTROLLERS, KINDS, controller_kind
from nmpc.controller.model import read_model_meta
from nmpc.controller.train import train
from nmpc.workflows.pipeline import artefact_keys
from nmpc.workflows.schema import WorkflowError, builtin_workflow, parse_workflow


def test_schema_accepts_exactly_the_table():
    base = builtin_workflow("smoke").to_dict()
    for name in CONTROLLERS:
        base["simulate"]["controllers"] = [name]
        assert parse_workflow(base).simulate.controllers == (name,)
    base["simulate"]["controllers"] = ["mpc"]
    with pytest.raises(WorkflowError, match="unknown controller 'mpc'"):
        parse_workflow(base)
    with pytest.raises(NmpcError, match=r"unknown controller 'mpc' \(one of neuro, frozen"):
        controller_kind("mpc")


def test_pipeline_keys_follow_what_a_kind_reads():
    """A kind that needs no model keeps its run key when training changes; a kind that does
    not learn keeps it when [online] changes."""
    wf = builtin_workflow("paper")
    data = wf.to_dict()
    data["simulate"]["controllers"] = list(CONTROLLERS)
    wf = parse_workflow(data)
    data["train"]["max_epochs"] = 7
    wf_train = parse_workflow(data)
    data = wf.to_dict()
    data["online"]["window"] = 3
    wf_online = parse_workflow(data)
    k0, k_train, k_online = (artefact_keys(w, "f" * 64, 0) for w in (wf, wf_train, wf_online))
    for name, kind in KINDS.items():
        key = f"simulate:nominal:{name}"
        assert (k0[key] != k_train[key]) == kind.needs_model, name
        assert (k0[key] != k_online[key]) == kind.learns, name


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    ds = make_dataset(tmp_path_factory.mktemp("d") / "ds.parquet", episodes=4, steps=40)
    return train(ds, small_workflow(max_epochs=2), tmp_path_factory.mktemp("m") / "m", quiet=True)


def test_model_records_the_collect_box_and_the_nmpc_uses_it(model_dir):
    wf = small_workflow()
    box = read_model_meta(model_dir)["joint_box_deg"]
    assert box == {"low": list(wf.collect.q_low_deg), "high": list(wf.collect.q_high_deg)}
    meta = read_model_meta(model_dir)
    neuro = controller_config(wf, KINDS["neuro"], meta)
    assert neuro.q_min_deg == wf.collect.q_low_deg and neuro.q_max_deg == wf.collect.q_high_deg
    # a kind without a model honours the workflow's joint limits (the [collect] box here)
    data = wf.to_dict()
    data["collect"]["q_low_deg"] = [-70.0, -30.0, -170.0, -150.0]
    wider = parse_workflow(data)
    oracle = controller_config(wider, KINDS["oracle"], None)
    assert oracle.q_min_deg == (-70.0, -30.0, -170.0, -150.0)
    assert oracle.q_max_deg == wf.collect.q_high_deg
    # ... while the model's kinds keep the box the model was trained in
    assert controller_config(wider, KINDS["neuro"], meta).q_min_deg == wf.collect.q_low_deg
    # bounds set in the workflow win over the model's box
    data = wf.to_dict()
    data["controller"]["q_min_deg"] = [-10.0, -10.0, -10.0, -10.0]
    data["controller"]["q_max_deg"] = [10.0, 10.0, 10.0, 10.0]
    own = controller_config(parse_workflow(data), KINDS["frozen"], meta)
    assert own.q_min_deg == (-10.0,) * 4 and own.q_max_deg == (10.0,) * 4


def test_preflight_returns_the_run_setup(model_dir, tmp_path):
    wf = small_workflow()
    setup = preflight(wf, model_dir, "nominal", "neuro", tmp_path / "run.mcap")
    assert setup.kind is KINDS["neuro"] and setup.model is not None
    assert setup.model_dir == Path(model_dir)
    assert setup.model_meta["joint_box_deg"]["low"] == list(wf.collect.q_low_deg)
    assert len(setup.obstacles) == len(wf.obstacles)
    ee = setup.path.reference(0.0)
    np.testing.assert_allclose(ee, wf.path.waypoints[0])
    free = preflight(wf, None, "nominal", "jacobian", tmp_path / "run.mcap")
    assert free.model is None and free.model_dir is None
    with pytest.raises(NmpcError, match="needs a trained model"):
        preflight(wf, None, "nominal", "frozen", tmp_path / "run.mcap")


def test_dompc_without_the_extra_is_one_line_error(model_dir, tmp_path, monkeypatch):
    """``--controller dompc`` without do-mpc: one line naming the extra, exit 2, no run."""
    from typer.testing import CliRunner

    from nmpc.cli.main import app

    monkeypatch.setitem(sys.modules, "do_mpc", None)  # import do_mpc raises ImportError
    out = tmp_path / "never.mcap"
    res = CliRunner().invoke(
        app, ["simulate", "smoke", "--model", str(model_dir), "-c", "dompc", "--out", str(out)]
    )
    assert res.exit_code == 2, res.output
    assert "pip install 'nmpc-arm[dompc]'" in res.output
    assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output
    assert not out.exists()
