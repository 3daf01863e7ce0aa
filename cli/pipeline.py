"""`nmpc pipeline`: the whole workflow in one command, cached, with quality checks."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape

from nmpc.cli._common import console, handle_errors


@handle_errors
def pipeline(
    workflow: Path | None = typer.Argument(
        None,
        help="Workflow TOML (or a built-in name: paper, fast, smoke); default: the paper workflow.",
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Output directory [default: data/pipeline/NAME]."
    ),
    only: str | None = typer.Option(
        None, "--only", help="Comma-separated stages to run: collect,train,simulate,report."
    ),
    force: bool = typer.Option(
        False, "--force", help="Re-run the selected stages even when up to date."
    ),
    seed: int | None = typer.Option(
        None, "--seed", help="Seed of every stage [default: the workflow's]."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Run collect -> train -> simulate (every scenario x controller) -> report, reusing
    up-to-date artefacts, and exit non-zero if a [checks] gate fails."""
    from nmpc.workflows import builtin_workflow, load_workflow
    from nmpc.workflows.pipeline import run_pipeline

    wf = builtin_workflow("paper") if workflow is None else load_workflow(workflow)
    out_dir = out if out is not None else Path("data") / "pipeline" / wf.name
    stages = [s.strip() for s in only.split(",") if s.strip()] if only else None
    log = (lambda _m: None) if json_out else console.print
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
        console.print(f"report: {result.out_dir / 'report' / 'index.html'}")
    failed = result.failed_checks
    if failed:
        if not json_out:
            names = ", ".join(sorted({f"{c.name} [{c.run}]" for c in failed}))
            typer.echo(f"error: failed checks: {names}", err=True)
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add the `pipeline` command to the root app."""
    app.command("pipeline")(pipeline)
