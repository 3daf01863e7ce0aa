"""`nmpc collect` (to be implemented)."""

import typer


def register(app: typer.Typer) -> None:
    """Add the `collect` command to the root app."""
