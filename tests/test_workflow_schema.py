import pytest

from nmpc.workflows import WorkflowError, builtin_workflow, builtin_workflow_names, load_workflow, parse_workflow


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
