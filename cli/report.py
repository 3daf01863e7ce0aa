"""``nmpc report RUN.mcap [RUN.mcap ...]``: figures, metrics and an HTML page from run logs."""

from __future__ import annotations

import re
from pathlib import Path

import typer

from nmpc.cli._common import (
    PlainCommand,
    err_console,
    force_option,
    handle_errors,
    out_option,
    quiet_option,
    seed_option,
)

__all__ = ["register"]


def default_out(runs: list[Path]) -> Path:
    """``data/reports/NAME``: the run's file name, or for several runs the name
    they share (the common prefix of their names, cut at a separator), with the
    number of runs; only letters, digits, ``.``, ``_`` and ``-``."""
    stems = [r.name.removesuffix(".mcap").removesuffix(".partial") for r in runs]
    if len(stems) == 1:
        name = stems[0]
    else:
        prefix = stems[0]
        for s in stems[1:]:
            while not s.startswith(prefix):
                prefix = prefix[:-1]
        prefix = re.sub(r"[^-_.]*$", "", prefix).strip("-_.")
        name = f"{prefix or 'runs'}-{len(stems)}-runs"
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.") or "report"
    return Path("data") / "reports" / name


@handle_errors
def _report(
    runs: list[Path] = typer.Argument(
        ...,
        metavar="RUN.mcap",
        help="MCAP run logs from `nmpc simulate`; several are compared in one report. "
        "Or one sweep directory from `nmpc sweep`.",
        show_default=False,
    ),
    out: Path | None = out_option(
        "DIR", "Report directory to write [default: data/reports/NAME, NAME from the run files]."
    ),
    formats: str | None = typer.Option(
        None,
        "--format",
        "-f",
        metavar="LIST",
        help="Comma-separated: html,png,svg,pdf [default: the workflow's report.formats].",
        show_default=False,
    ),
    seed: int | None = seed_option("none; the report draws no random numbers"),
    force: bool = force_option("an existing report directory"),
    quiet: bool = quiet_option("stdout: only the path"),
) -> None:
    """Turn run logs into the paper's figures, metrics.json, index.html and report.pdf.

    Writes the directory data/reports/NAME (or --out) and prints, as the last line
    on stdout, the path of its index.html (or of the directory without html).
    --seed is accepted like in every stage and recorded in metrics.json.
    """
    from nmpc.data.runlog import read_run
    from nmpc.report import make_report
    from nmpc.report.metrics import run_workflow
    from nmpc.report.sweep import is_sweep_dir, make_sweep_report

    if len(runs) == 1 and is_sweep_dir(runs[0]):
        path = make_sweep_report(runs[0], out, force=force)
        typer.echo(str(path / "index.html"))
        return
    logs = [read_run(r) for r in runs]
    fmts = formats if formats is not None else run_workflow(logs[0]).report.formats
    path = make_report(
        logs, out or default_out(runs), formats=fmts, force=force, quiet=quiet, seed=seed
    )
    for log in logs:
        if log.truncated:
            err_console.print(
                f"warning: {log.path} is incomplete ({log.status}); "
                f"reported up to t = {log.t_end:g} s",
                markup=False,
                highlight=False,
            )
    typer.echo(str(path / "index.html") if (path / "index.html").exists() else str(path))


def register(app: typer.Typer) -> None:
    """Add the ``report`` command to the root app."""
    app.command("report", cls=PlainCommand)(_report)
