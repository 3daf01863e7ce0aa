"""Pipeline caching, manifest and checks, with the stage functions replaced by
recording fakes (the real stages are exercised by their own tests and by the
smoke pipeline run in CI)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

import nmpc.controller.closed_loop as closed_loop_mod
import nmpc.controller.train as train_mod
import nmpc.data.collect as collect_mod
import nmpc.data.runlog as runlog_mod
import nmpc.plant_fmu.build as build_mod
import nmpc.report as report_mod
import nmpc.workflows.pipeline as pipeline_mod
from nmpc.cli.main import app
from nmpc.data.artefact import atomic_dir, atomic_path
from nmpc.workflows import load_workflow
from nmpc.workflows.pipeline import run_pipeline

TOML = """
extends = "paper"
name = "tiny"
[simulate]
scenarios = ["nominal", "payload"]
controllers = ["neuro", "oracle"]
[checks]
max_rms_error_m = {rms}
"""


class Fakes:
    def __init__(self, tmp: Path, rms: float = 0.01) -> None:
        self.calls: list[str] = []
        self.rms = rms
        self.fail_on: str | None = None
        self.fmu = tmp / "fake.fmu"
        self.fmu.write_bytes(b"fmu")

    def install(self, mp: pytest.MonkeyPatch) -> None:
        mp.setattr(build_mod, "ensure_fmu", lambda: self.fmu)
        mp.setattr(collect_mod, "collect", self.collect)
        mp.setattr(train_mod, "train", self.train)
        mp.setattr(closed_loop_mod, "simulate", self.simulate)
        mp.setattr(report_mod, "make_report", self.report)
        mp.setattr(runlog_mod, "read_run", lambda p: Path(p).read_text())
        mp.setattr(report_mod, "compute_metrics", lambda log: json.loads(log))
        mp.setattr(pipeline_mod, "content_sha256", lambda p: f"content of {Path(p).name}")

    def collect(self, wf, out, seed=None, force=False, quiet=False):
        self.calls.append("collect")
        with atomic_path(out, force=force) as tmp:
            tmp.write_text(f"data {seed}")
        return Path(out)

    def train(self, ds, wf, out, seed=None, force=False, quiet=False):
        self.calls.append("train")
        with atomic_dir(out, force=force) as tmp:
            (tmp / "model.json").write_text("{}")
        return Path(out)

    def simulate(self, wf, model, scen, ctrl, out, seed=None, force=False, quiet=False):
        self.calls.append(f"simulate:{scen}:{ctrl}")
        with atomic_path(out, force=force) as tmp:
            tmp.write_text(
                json.dumps(
                    {"rms_tracking_error_m": self.rms, "collision_count": 0, "violation_count": 0}
                )
            )
            if self.fail_on == f"{scen}:{ctrl}":
                raise RuntimeError("simulated crash")
        return Path(out)

    def report(self, runs, out, formats=(), force=False, **_kw):
        self.calls.append("report")
        with atomic_dir(out, force=force) as tmp:
            (tmp / "index.html").write_text("<html></html>")
        return Path(out)


@pytest.fixture
def setup(tmp_path, monkeypatch):
    fakes = Fakes(tmp_path)
    fakes.install(monkeypatch)
    wf_file = tmp_path / "tiny.toml"
    wf_file.write_text(TOML.format(rms=0.05))
    return fakes, wf_file, tmp_path / "out"


def _last(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())["last_invocation"]


def test_second_run_does_no_stage_work(setup):
    fakes, wf_file, out = setup
    wf = load_workflow(wf_file)
    first = run_pipeline(wf, out)
    assert set(first.ran) == {"collect", "train", "report"} | {
        f"simulate:{s}:{c}" for s in ("nominal", "payload") for c in ("neuro", "oracle")
    }
    assert _last(out)["ran"] == first.ran
    n_calls = len(fakes.calls)
    second = run_pipeline(wf, out)
    assert second.ran == [] and _last(out)["ran"] == []
    assert len(fakes.calls) == n_calls
    manifest = json.loads((out / "manifest.json").read_text())
    for name, art in manifest["artefacts"].items():
        assert (out / art["path"]).exists(), name
        assert len(art["key"]) == 16 and art["sha256"]


def test_controller_change_reruns_only_simulate_and_report(setup):
    fakes, wf_file, out = setup
    run_pipeline(load_workflow(wf_file), out)
    wf_file.write_text(TOML.format(rms=0.05) + "[controller]\nR = 0.3\n")
    again = run_pipeline(load_workflow(wf_file), out)
    assert "collect" not in again.ran and "train" not in again.ran
    assert {r for r in again.ran if r.startswith("simulate:")} == {
        f"simulate:{s}:{c}" for s in ("nominal", "payload") for c in ("neuro", "oracle")
    }
    assert "report" in again.ran


def test_online_change_reruns_only_the_learning_controller(setup):
    fakes, wf_file, out = setup
    run_pipeline(load_workflow(wf_file), out)
    wf_file.write_text(TOML.format(rms=0.05) + "[online]\nwindow = 7\n")
    again = run_pipeline(load_workflow(wf_file), out)
    assert sorted(again.ran) == ["report", "simulate:nominal:neuro", "simulate:payload:neuro"]


def test_interrupted_stage_leaves_nothing_marked_up_to_date(setup):
    fakes, wf_file, out = setup
    fakes.fail_on = "payload:neuro"
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_pipeline(load_workflow(wf_file), out)
    runs = list((out / "runs").glob("payload-neuro-*.mcap"))
    assert runs == []
    manifest = json.loads((out / "manifest.json").read_text())
    assert "simulate:payload:neuro" not in manifest["artefacts"]
    fakes.fail_on = None
    fakes.calls.clear()
    again = run_pipeline(load_workflow(wf_file), out)
    assert "simulate:payload:neuro" in again.ran
    assert "collect" not in again.ran and "simulate:nominal:neuro" not in again.ran


def test_failed_check_exits_nonzero_and_names_it(setup):
    fakes, wf_file, out = setup
    wf_file.write_text(TOML.format(rms=0.001))
    res = CliRunner().invoke(app, ["pipeline", str(wf_file), "--out", str(out), "--quiet"])
    assert res.exit_code == 1
    assert "max_rms_error_m" in res.output
    wf_file.write_text(TOML.format(rms=0.05))
    res = CliRunner().invoke(app, ["pipeline", str(wf_file), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    payload = json.loads(res.output)
    assert payload["passed"] and payload["ran"] == []  # checks are not an input of any artefact


def test_only_requires_existing_upstream(setup):
    fakes, wf_file, out = setup
    res = CliRunner().invoke(
        app, ["pipeline", str(wf_file), "--out", str(out), "--only", "simulate"]
    )
    assert res.exit_code == 2
    assert "does not exist yet" in res.output
    res = CliRunner().invoke(app, ["pipeline", str(wf_file), "--out", str(out), "--only", "bogus"])
    assert res.exit_code == 2 and "unknown stage" in res.output


def test_stdout_carries_results_and_the_stage_log_goes_to_stderr(setup):
    fakes, wf_file, out = setup
    res = CliRunner().invoke(app, ["pipeline", str(wf_file), "--out", str(out)])
    assert res.exit_code == 0, res.output
    lines = res.stdout.strip().splitlines()
    assert lines[-1] == str(out / "report" / "index.html")
    assert not any("running" in ln or "up to date" in ln for ln in lines)
    assert "running collect" in res.stderr and "running simulate:payload:oracle" in res.stderr
    # piped: no progress bar characters, and no line broken inside
    assert "━" not in res.stderr
    assert all(ln.startswith(("running", "up to date")) for ln in res.stderr.strip().splitlines())
    res = CliRunner().invoke(app, ["pipeline", str(wf_file), "--out", str(out), "--quiet"])
    assert res.exit_code == 0 and res.stderr == ""


def _metrics(rms: float, collisions: int = 0) -> dict:
    return {"rms_tracking_error_m": rms, "collision_count": collisions, "violation_count": 0}


def test_checks_scoped_to_scenarios_and_the_learning_gain() -> None:
    """The limits gate only ``checks.scenarios``; ``min_learning_gain`` compares the frozen and
    neuro runs of its scenario, and fails when either run is missing."""
    from nmpc.workflows.pipeline import evaluate_checks
    from nmpc.workflows.schema import builtin_workflow

    wf = builtin_workflow("smoke")
    assert wf.checks.scenarios == ("nominal",) and wf.checks.min_learning_gain == {"payload": 1.5}
    runs = {
        "nominal/neuro": _metrics(0.01),
        "nominal/frozen": _metrics(0.01),
        "payload/neuro": _metrics(0.40, collisions=1),  # not gated by the limits
        "payload/frozen": _metrics(0.95, collisions=1),
    }
    res = evaluate_checks(wf, runs)
    assert {r.run for r in res if r.name != "min_learning_gain"} == {
        "nominal/neuro",
        "nominal/frozen",
    }
    gain = [r for r in res if r.name == "min_learning_gain"]
    assert len(gain) == 1 and gain[0].passed and gain[0].value == pytest.approx(0.95 / 0.40)
    assert all(r.passed for r in res)
    # a learner that does nothing: frozen and neuro alike
    runs["payload/neuro"] = _metrics(0.90)
    (g,) = [r for r in evaluate_checks(wf, runs) if r.name == "min_learning_gain"]
    assert not g.passed and "FAILED: min_learning_gain [payload/neuro]" in g.describe()
    # the frozen run is missing (it crashed, say): the gate fails
    del runs["payload/frozen"]
    (g,) = [r for r in evaluate_checks(wf, runs) if r.name == "min_learning_gain"]
    assert not g.passed and g.value is None
    # a workflow that does not simulate the frozen nets (or the scenario) at all, e.g. one
    # extending smoke: the inherited gate is not evaluated
    for upd in ({"controllers": ("neuro", "oracle")}, {"scenarios": ("nominal",)}):
        sim = wf.simulate.model_copy(update=upd)
        wf_sub = wf.model_copy(update={"simulate": sim})
        assert not [r for r in evaluate_checks(wf_sub, runs) if r.name == "min_learning_gain"]
    # the paper workflow (the default pipeline) gates the same way
    paper = builtin_workflow("paper")
    assert paper.checks.scenarios == ("nominal",)
    assert paper.checks.min_learning_gain == {"payload": 1.5}
    # without checks.scenarios every run is gated
    wf_all = wf.model_copy(update={"checks": wf.checks.model_copy(update={"scenarios": None})})
    runs["payload/frozen"] = _metrics(0.95, collisions=1)
    failed = [r for r in evaluate_checks(wf_all, runs) if not r.passed]
    assert ("max_collisions", "payload/frozen") in {(r.name, r.run) for r in failed}


def test_checks_refuse_unknown_scenarios() -> None:
    from nmpc.workflows.schema import Workflow, builtin_workflow

    base = builtin_workflow("smoke").to_dict()
    for bad in ({"scenarios": ["nope"]}, {"min_learning_gain": {"nope": 2.0}}):
        d = {**base, "checks": {**base["checks"], **bad}}
        with pytest.raises(ValueError, match="unknown scenario 'nope'"):
            Workflow.model_validate(d)
    d = {**base, "checks": {**base["checks"], "min_learning_gain": {"payload": -1.0}}}
    with pytest.raises(ValueError, match="positive"):
        Workflow.model_validate(d)
