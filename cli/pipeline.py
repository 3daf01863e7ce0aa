"""`nmpc pipeline`: the whole workflow in one command, cached, with quality checks."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape

from nmpc.cli._common import (
    PlainCommand,
    console,
    err_console,
    handle_errors,
    out_option,
    quiet_option,
    seed_option,
    workflow_argument,
)


@handle_errors
def pipeline(
    workflow: str | None = workflow_argument(None, "[default: paper]"),
    out: Path | None = out_option(
        "DIR", "Output directory [default: data/pipeline/NAME, NAME: the workflow's name]."
    ),
    only: str | None = typer.Option(
        None,
        "--only",
        metavar="LIST",
        help="Comma-separated stages to run: collect,train,simulate,report [default: all].",
        show_default=False,
    ),
    force: bool = typer.Option(
        False, "--force", help="Re-run the selected stages even when up to date."
    ),
    seed: int | None = seed_option("the workflow's seed, for every stage"),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
    quiet: bool = quiet_option("no stage log"),
) -> None:
    """Run collect -> train -> simulate (every scenario x controller) -> report, reusing
    up-to-date artefacts; exit code 1 if a [checks] gate fails.

    Writes under data/pipeline/NAME (or --out): datasets/, models/, runs/*.mcap,
    report/index.html (+ report.pdf) and manifest.json. The stage log and the
    progress bars go to stderr; the checks, a summary and the report's path
    (the last line) to stdout.
    """
    from nmpc.workflows import builtin_workflow, load_workflow
    from nmpc.workflows.pipeline import run_pipeline

    wf = builtin_workflow("paper") if workflow is None else load_workflow(workflow)
    out_dir = out if out is not None else Path("data") / "pipeline" / wf.name
    stages = [s.strip() for s in only.split(",") if s.strip()] if only else None

    def log(msg: str) -> None:
        if not (quiet or json_out):
            err_console.print(msg)

    result = run_pipeline(
        wf, out_dir, only=stages, force=force, seed=seed, quiet=quiet or json_out, log=log
    )
    if json_out:
        typer.echo(json.dumps(result.to_dict(), indent=2))
    else:
        for c in result.checks:
            console.print(("[green]" if c.passed else "[red]") + escape(c.describe()))
        console.print(
            f"ran {len(result.ran)} stage(s), reused {len(result.reused)}, {result.wall_s:.1f} s; "
            f"manifest: {result.manifest_path}"
        )
        typer.echo(str(result.out_dir / "report" / "index.html"))
    failed = result.failed_checks
    if failed:
        if not json_out:
            names = ", ".join(sorted({f"{c.name} [{c.run}]" for c in failed}))
            typer.echo(f"error: failed checks: {names}", err=True)
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add the `pipeline` command to the root app."""
    app.command("pipeline", cls=PlainCommand)(pipeline)
