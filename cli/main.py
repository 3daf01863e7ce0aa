"""``nmpc``: collect -> train -> simulate -> report, plus ``fmu`` and ``pipeline``.

Each stage lives in its own module and registers itself on :data:`app`; heavy
libraries (torch, matplotlib, fmpy) are imported inside the commands so that
``nmpc --help`` stays fast. Help is plain text (no rich markup, so bracketed
phrases such as ``[default: ...]`` or ``[checks]`` print as written).
"""

from __future__ import annotations

import typer

from nmpc import __version__
from nmpc.cli import collect, fmu, layout, pipeline, report, simulate, sweep, train
from nmpc.cli._common import OneLineErrorGroup, _builtin_names

app = typer.Typer(
    name="nmpc",
    cls=OneLineErrorGroup,
    help=(
        "Adaptive neuro-NMPC of a redundant 4-DOF arm: FMU plant, neural models, "
        "co-simulation, reports.\n\n"
        "Stages: collect -> train -> simulate -> report; `nmpc pipeline` chains them. "
        "WORKFLOW is always the first positional argument (a file or a built-in name: "
        f"{_builtin_names()}). Results and their paths go to stdout; progress bars to "
        "stderr, only on a terminal."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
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
app.add_typer(layout.app, name="layout")
for _mod in (collect, train, simulate, report, pipeline, sweep):
    _mod.register(app)


def main() -> None:
    import signal

    if hasattr(signal, "SIGXFSZ"):  # over a file-size limit a write fails (EFBIG), no kill
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    app()


if __name__ == "__main__":
    main()
