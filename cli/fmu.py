"""`nmpc fmu build|info|validate` (to be implemented)."""

import typer

app = typer.Typer(help="Build, inspect and validate the plant FMU.", no_args_is_help=True)
