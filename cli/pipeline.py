"""`nmpc pipeline` (to be implemented)."""

import typer


def register(app: typer.Typer) -> None:
    """Add the `pipeline` command to the root app."""
