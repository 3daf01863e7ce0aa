"""The command line as a whole: the rendered help of every command, the shared
flag conventions (WORKFLOW first and positional, one meaning per short flag, a
range-checked --seed everywhere), one-line usage errors, the progress convention
(stderr, only on a terminal) and clean report folder names."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
import typer
from rich.console import Console
from typer.testing import CliRunner

from nmpc.cli.main import app
from nmpc.cli.report import default_out

runner = CliRunner()
STAGES = ("collect", "train", "simulate", "report", "pipeline")


def _commands() -> dict[tuple[str, ...], object]:
    root = typer.main.get_command(app)
    out: dict[tuple[str, ...], object] = {(): root}

    def walk(path: tuple[str, ...], group) -> None:
        for name, cmd in group.commands.items():
            out[(*path, name)] = cmd
            if hasattr(cmd, "commands"):
                walk((*path, name), cmd)

    walk((), root)
    return out


COMMANDS = _commands()


def _plain(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)


def _norm(text: str) -> str:
    return " ".join(text.split())


@pytest.mark.parametrize("path", list(COMMANDS), ids=lambda p: " ".join(p) or "nmpc")
def test_help_keeps_every_phrase_and_shows_defaults(path):
    res = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "100"})
    assert res.exit_code == 0, res.output
    text = res.stdout
    flat = _norm(re.sub(r"-\n\s+", "-", text))  # the formatter may wrap after a hyphen
    # nothing swallowed: no empty brackets, no "word ." left by a vanished phrase
    assert not re.search(r"\[\s*\]|\(\s*\)|\{\s*\}", text), text
    assert not re.search(r"\w \.(\s|$)", text), text
    # no type annotations such as <bool>, <str>, <path>; no braces around arguments
    assert not re.search(r"<[a-z][\w\[\], ]*>", text), text
    assert "{" not in text.split("\n\n")[0], text
    cmd = COMMANDS[path]
    for param in getattr(cmd, "params", []):
        if param.help:  # every help sentence is printed in full, brackets included
            assert _norm(param.help) in flat, (param.name, param.help)
        if param.param_type_name != "option" or param.is_flag or param.name == "help":
            continue
        if param.default is None:
            assert "[default:" in (param.help or ""), f"{param.name}: no default stated"
        else:
            assert f"[default: {param.default}" in flat, (param.name, flat)
    if len(path) == 1 and path[0] in STAGES:
        # where the output goes and what stdout carries
        assert "data/" in flat and "stdout" in flat, flat


def test_conventions_shared_by_every_stage():
    shorts: dict[str, set[str]] = {}
    for cmd in COMMANDS.values():
        for param in getattr(cmd, "params", []):
            for opt in getattr(param, "opts", []):
                if re.fullmatch(r"-\w", opt):
                    shorts.setdefault(opt, set()).add(param.name)
    assert {k: v for k, v in shorts.items() if len(v) > 1} == {}
    assert shorts["-c"] == {"controller"}
    for name in STAGES:
        cmd = COMMANDS[(name,)]
        params = {p.name: p for p in cmd.params}
        for opt in ("seed", "quiet", "out", "force"):
            assert opt in params, (name, opt)
        assert params["seed"].metavar == "SEED"
        args = [p for p in cmd.params if p.param_type_name == "argument"]
        if name != "report":
            assert args[0].name == "workflow" and args[0].metavar == "WORKFLOW", name
        assert not any(
            p.name in ("config", "workflow") for p in cmd.params if p.param_type_name == "option"
        )


_ARGS = {
    "collect": ["smoke"],
    "train": ["smoke"],
    "simulate": ["smoke"],
    "report": ["run.mcap"],
    "pipeline": ["smoke"],
}


@pytest.mark.parametrize("name", STAGES)
def test_seed_range_is_checked_by_every_stage(name, tmp_path):
    cmd = COMMANDS[(name,)]
    for ok in (0, 2**32 - 1):
        ctx = cmd.make_context(name, [*_ARGS[name], "--seed", str(ok)])
        assert ctx.params["seed"] == ok
    for bad in ("-1", str(2**32), "x"):
        res = runner.invoke(app, [name, *_ARGS[name], "--seed", bad, "--out", str(tmp_path / "o")])
        assert res.exit_code == 2, (name, bad, res.output)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and "--seed" in lines[0], (
            res.stderr
        )
        assert "Traceback" not in res.output
    assert not (tmp_path / "o").exists()


def test_usage_errors_are_one_line():
    for args in (["simulate"], ["simulate", "smoke", "--bogus"], ["train", "smoke", "-c", "x"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, res.output
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr


def test_stage_bar_only_on_a_terminal_and_not_quiet():
    from nmpc.progress import StageBar

    for terminal, quiet, drawn in ((True, False, True), (True, True, False), (False, False, False)):
        buf = io.StringIO()
        con = Console(file=buf, force_terminal=terminal, width=100)
        with StageBar("simulate", 10.0, label="nominal/neuro", quiet=quiet, console=con) as bar:
            bar.update(5.0)
        assert bar.enabled is drawn
        assert ("simulate nominal/neuro" in _plain(buf.getvalue())) is drawn, buf.getvalue()


def test_default_console_for_bars_is_stderr():
    from nmpc.progress import bar_console

    assert bar_console().file is __import__("sys").stderr


def test_simulate_draws_its_bar_on_a_terminal(tmp_path, monkeypatch):
    """The bar belongs to the simulation itself, so `nmpc pipeline` shows it too."""
    import nmpc.progress as progress_mod
    from nmpc.controller.closed_loop import simulate
    from nmpc.workflows.schema import builtin_workflow

    buf = io.StringIO()
    monkeypatch.setattr(
        progress_mod, "bar_console", lambda: Console(file=buf, force_terminal=True, width=120)
    )
    wf = builtin_workflow("smoke")
    wf = wf.model_copy(
        update={
            "scenarios": {
                **wf.scenarios,
                "nominal": wf.scenarios["nominal"].model_copy(update={"duration_s": 1.0}),
            }
        }
    )
    out = simulate(wf, None, "nominal", "jacobian", tmp_path / "r.mcap")
    assert out.is_file()
    drawn = _plain(buf.getvalue())
    assert "simulate nominal/jacobian" in drawn and "1.0/1 s simulated" in drawn
    buf.truncate(0)
    simulate(wf, None, "nominal", "jacobian", tmp_path / "q.mcap", quiet=True)
    assert buf.getvalue().strip("\x00") == ""


def test_report_folder_names_are_clean():
    p = [Path("runs/smoke-nominal-neuro.mcap"), Path("runs/smoke-nominal-frozen.mcap")]
    assert default_out(p[:1]) == Path("data/reports/smoke-nominal-neuro")
    assert default_out(p) == Path("data/reports/smoke-nominal-2-runs")
    odd = [Path("a b+c.mcap"), Path("x.mcap")]
    assert re.fullmatch(r"[A-Za-z0-9._-]+", default_out(odd).name)
    assert "+" not in default_out(odd).name
