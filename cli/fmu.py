"""``nmpc fmu build|info|validate``: build, inspect and validate the plant FMU."""

from __future__ import annotations

from pathlib import Path

import typer

from nmpc.cli._common import (
    PlainCommand,
    console,
    err_console,
    force_option,
    handle_errors,
    out_option,
)

__all__ = ["app"]

app = typer.Typer(help="Build, inspect and validate the plant FMU.", no_args_is_help=True)


def _default_fmu(fmu: Path | None) -> Path:
    if fmu is not None:
        return fmu
    from nmpc.plant_fmu.build import ensure_fmu

    return ensure_fmu()


@app.command("build", cls=PlainCommand)
@handle_errors
def _build(
    out: Path | None = out_option(
        "DIR",
        "Directory for NmpcArm.fmu [default: the cache, ~/.cache/nmpc-arm/fmu or $NMPC_CACHE_DIR/fmu].",
    ),
    force: bool = force_option("an existing FMU (rebuild)"),
) -> None:
    """Compile the plant FMU; the last line printed is the path of the .fmu file."""
    from nmpc.plant_fmu.build import build_fmu

    path = build_fmu(out, force=force)
    typer.echo(str(path))


@app.command("info", cls=PlainCommand)
@handle_errors
def _info(
    fmu: Path | None = typer.Argument(
        None, metavar="FMU", help="FMU file [default: the cached build].", show_default=False
    ),
) -> None:
    """List the FMU's variables: name, causality, variability, start, unit."""
    from rich.table import Table

    from nmpc.plant_fmu.info import fmu_variables

    path = _default_fmu(fmu)
    table = Table(title=str(path))
    for col in ("name", "causality", "variability", "start", "unit"):
        table.add_column(col)
    for v in fmu_variables(path):
        table.add_row(v["name"], v["causality"], v["variability"], v["start"], v["unit"])
    console.print(table)


@app.command("validate", cls=PlainCommand)
@handle_errors
def _validate(
    fmu: Path | None = typer.Argument(
        None, metavar="FMU", help="FMU file [default: the cached build].", show_default=False
    ),
) -> None:
    """Run fmpy's validation; exit code 1 if it reports any problem."""
    from nmpc.plant_fmu.info import validate

    path = _default_fmu(fmu)
    problems = validate(path)
    for p in problems:
        err_console.print(f"problem: {p}", markup=False, highlight=False)
    if problems:
        err_console.print(f"{path}: {len(problems)} problem(s)", markup=False, highlight=False)
        raise typer.Exit(1)
    console.print(f"{path}: no problems found", markup=False, highlight=False)
