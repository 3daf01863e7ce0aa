"""`nmpc simulate` (to be implemented)."""

import typer


def register(app: typer.Typer) -> None:
    """Add the `simulate` command to the root app."""
