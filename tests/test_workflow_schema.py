import pytest

from nmpc.workflows import (
    WorkflowError,
    builtin_workflow,
    builtin_workflow_names,
    load_workflow,
    parse_workflow,
)


def test_builtin_paper_matches_spec():
    wf = builtin_workflow("paper")
    assert wf.Ts == 0.5 and wf.controller.Np == 5 and wf.controller.Nc == 1
    assert len(wf.obstacles) == 4
    assert wf.scenarios["payload"].events[0].t == 25.0
    assert wf.scenarios["payload"].events[0].set == {"payload_mass": 20.0}
    assert "paper" in builtin_workflow_names()


@pytest.mark.parametrize(
    "data, key",
    [
        ({"foo": 1}, "foo"),
        ({"Ts": 0}, "Ts"),
        ({"controller": {"Np": 2, "Nc": 3}}, "controller"),
        ({"collect": {"episodes": 0}}, "collect.episodes"),
        ({"scenarios": {"a": {"events": [{"t": 1, "set": {"nope": 1}}]}}}, "set"),
    ],
)
def test_bad_values_name_the_key(data, key):
    with pytest.raises(WorkflowError, match=key.replace(".", r"\.")):
        parse_workflow(data)


def test_malformed_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("Ts = [")
    with pytest.raises(WorkflowError, match="malformed TOML"):
        load_workflow(p)
    with pytest.raises(WorkflowError, match="not found"):
        load_workflow(tmp_path / "missing.toml")


def test_extends_overrides_only_what_differs(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('extends = "paper"\nname = "mine"\n[controller]\nNp = 7\n')
    wf, base = load_workflow(p), builtin_workflow("paper")
    assert wf.name == "mine" and wf.controller.Np == 7
    assert wf.controller.Nc == base.controller.Nc and wf.obstacles == base.obstacles
    child = tmp_path / "child.toml"
    child.write_text('extends = "mine.toml"\n[controller]\nNc = 2\n')
    wf2 = load_workflow(child)
    assert (wf2.controller.Np, wf2.controller.Nc) == (7, 2)
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "no-such-workflow"\n')
    with pytest.raises(WorkflowError, match="no workflow 'no-such-workflow'"):
        load_workflow(bad)


def test_smoke_workflow_is_small_version_of_paper():
    smoke, paper = builtin_workflow("smoke"), builtin_workflow("paper")
    assert smoke.obstacles == paper.obstacles and smoke.path == paper.path
    assert (
        smoke.collect.episodes * smoke.collect.steps_per_episode
        < paper.collect.episodes * paper.collect.steps_per_episode
    )
    assert all(s.duration_s <= 10.0 for s in smoke.scenarios.values())


def test_controller_voltage_bound_defaults_to_the_plant_and_may_not_exceed_it():
    wf = parse_workflow({"plant": {"V_max": 12.0}})
    assert wf.controller.V_max == 12.0
    assert (
        parse_workflow({"plant": {"V_max": 12.0}, "controller": {"V_max": 6.0}}).controller.V_max
        == 6.0
    )
    with pytest.raises(WorkflowError, match="exceeds the plant's saturation"):
        parse_workflow({"plant": {"V_max": 12.0}, "controller": {"V_max": 24.0}})


def test_one_seed_field():
    with pytest.raises(WorkflowError, match=r"train\.seed: unknown key"):
        parse_workflow({"train": {"seed": 3}})


def test_plant_defaults_are_the_fmu_table(fmu_path):
    """PlantConfig's fields and defaults are the FMU's tunable parameters (plus the fixed
    RK4 step); checked against the parameters a freshly built FMU reports."""
    from nmpc.plant_fmu.plant import Plant
    from nmpc.workflows.schema import PlantConfig

    with Plant(fmu_path) as p:
        fmu = p.get_params()
    ours = PlantConfig().fmu_parameters()
    assert set(ours) - {"solver_step"} == set(fmu) - {"solver_step"}
    for k, v in fmu.items():
        assert ours[k] == pytest.approx(v, rel=0, abs=0), k


def test_builtin_name_wins_over_a_directory_of_that_name(tmp_path, monkeypatch):
    (tmp_path / "paper").mkdir()  # e.g. a pipeline output folder named after the workflow
    monkeypatch.chdir(tmp_path)
    assert load_workflow("paper") == builtin_workflow("paper")
