"""`nmpc report` (to be implemented)."""

import typer


def register(app: typer.Typer) -> None:
    """Add the `report` command to the root app."""
