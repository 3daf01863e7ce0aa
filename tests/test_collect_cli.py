"""``nmpc collect`` bad input: one-line errors, exit code 2, no file left behind.

All of these fail before the plant is touched, so they need no FMU.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from nmpc.cli.main import app

runner = CliRunner()


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


def _toml(tmp_path: Path, text: str) -> Path:
    """A workflow file that starts from the built-in smoke workflow."""
    p = tmp_path / "wf.toml"
    p.write_text(text if text.startswith("Ts = [") else 'extends = "smoke"\n' + text)
    return p


def _error(result, *needles: str) -> str:
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err, err
    assert "Traceback" not in result.output
    for n in needles:
        assert n in err, err
    return err


@pytest.mark.parametrize(
    "text, needles",
    [
        ("Ts = [", ("malformed TOML",)),
        ("Ts = 0.5\nbogus = 1\n", ("bogus", "unknown key")),
        ("[collect]\nepisodes = 4\nspeed = 3\n", ("collect.speed", "unknown key")),
        ("Ts = 0\n", ("Ts",)),
        ("Ts = -0.5\n", ("Ts",)),
        ("[collect]\nepisodes = 0\n", ("collect.episodes",)),
        (
            "[collect]\nq_low_deg = [0, 0, 0, 0]\nq_high_deg = [10, 10, 10, 10]\n",
            ("edge_margin_deg",),
        ),
    ],
)
def test_bad_workflow(tmp_path, text, needles):
    wf = _toml(tmp_path, text)
    out = tmp_path / "out" / "d.parquet"
    res = runner.invoke(app, ["collect", str(wf), "--out", str(out), "--quiet"])
    _error(res, *needles)
    assert _files(tmp_path) == {"wf.toml"}


def test_missing_workflow(tmp_path):
    res = runner.invoke(
        app, ["collect", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "d.parquet")]
    )
    _error(res, "not found")


def test_existing_output_without_force(tmp_path):
    wf = _toml(tmp_path, "[collect]\nepisodes = 1\nsteps_per_episode = 2\n")
    out = tmp_path / "d.parquet"
    out.write_bytes(b"keep me")
    res = runner.invoke(app, ["collect", str(wf), "--out", str(out), "--quiet"])
    _error(res, "exists", "--force")
    assert out.read_bytes() == b"keep me"
    assert _files(tmp_path) == {"wf.toml", "d.parquet"}


def test_unwritable_output_directory(tmp_path):
    wf = _toml(tmp_path, "[collect]\nepisodes = 1\nsteps_per_episode = 2\n")
    blocker = tmp_path / "file"
    blocker.write_text("a file where a directory should be")
    res = runner.invoke(
        app, ["collect", str(wf), "--out", str(blocker / "sub" / "d.parquet"), "--quiet"]
    )
    _error(res, "cannot create output directory")
    assert _files(tmp_path) == {"wf.toml", "file"}


def test_negative_seed_is_a_usage_error(tmp_path):
    wf = _toml(tmp_path, "")
    res = runner.invoke(
        app, ["collect", str(wf), "--seed", "-1", "--out", str(tmp_path / "d.parquet")]
    )
    assert res.exit_code == 2
    assert _files(tmp_path) == {"wf.toml"}


def test_help_lists_options():
    res = runner.invoke(app, ["collect", "--help"])
    assert res.exit_code == 0
    for opt in ("--out", "--seed", "--force", "--quiet"):
        assert opt in res.output
