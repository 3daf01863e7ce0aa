"""`nmpc train` (to be implemented)."""

import typer


def register(app: typer.Typer) -> None:
    """Add the `train` command to the root app."""
