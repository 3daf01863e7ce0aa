"""``nmpc report RUN.mcap [RUN2.mcap ...]``: figures, metrics and an HTML page from run logs."""

from __future__ import annotations

from pathlib import Path

import typer

from nmpc.cli._common import err_console, handle_errors

__all__ = ["register"]


def _default_out(runs: list[Path]) -> Path:
    stems = [r.name.removesuffix(".mcap") for r in runs]
    name = stems[0] if len(stems) == 1 else f"{stems[0]}+{len(stems) - 1}"
    return Path("data") / "reports" / name


@handle_errors
def _report(
    runs: list[Path] = typer.Argument(
        ..., help="MCAP run logs (nmpc simulate); several are overlaid."
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Report directory [default: data/reports/NAME]."
    ),
    formats: str | None = typer.Option(
        None,
        "--format",
        "-f",
        help="Comma-separated: html,png,svg,pdf [default: the workflow's report.formats].",
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing report directory."),
) -> None:
    """Turn run logs into the paper's figures, metrics.json and index.html."""
    from nmpc.data.runlog import read_run
    from nmpc.report import make_report
    from nmpc.report.metrics import run_workflow

    logs = [read_run(r) for r in runs]
    fmts = formats if formats is not None else run_workflow(logs[0]).report.formats
    path = make_report(logs, out or _default_out(runs), formats=fmts, force=force)
    for log in logs:
        if log.truncated:
            err_console.print(
                f"[yellow]warning:[/yellow] {log.path} is incomplete ({log.status}); reported up to t = {log.t_end:g} s"
            )
    typer.echo(str(path / "index.html") if (path / "index.html").exists() else str(path))


def register(app: typer.Typer) -> None:
    """Add the ``report`` command to the root app."""
    app.command("report")(_report)
