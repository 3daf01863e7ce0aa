"""``nmpc``: collect -> train -> simulate -> report, plus ``fmu`` and ``pipeline``.

Each stage lives in its own module and registers itself on :data:`app`; heavy
libraries (torch, matplotlib, fmpy) are imported inside the commands so that
``nmpc --help`` stays fast.
"""

from __future__ import annotations

import typer

from nmpc import __version__
from nmpc.cli import collect, fmu, pipeline, report, simulate, train

app = typer.Typer(
    name="nmpc",
    help="Adaptive neuro-NMPC of a redundant 4-DOF arm: FMU plant, neural models, co-simulation, reports.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"nmpc-arm {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version."
    ),
) -> None:
    """nmpc-arm command line."""


app.add_typer(fmu.app, name="fmu")
for _mod in (collect, train, simulate, report, pipeline):
    _mod.register(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
