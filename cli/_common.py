"""Shared CLI plumbing: one-line errors with exit code 2, consoles, and the
arguments and options every command spells the same way.

Conventions (README, "Command-line conventions"): the workflow is always the
first positional argument (``WORKFLOW``: a file or a built-in name); ``-o/--out``
is where the result goes; ``--seed SEED`` (0 <= SEED < 2**32) defaults to the
workflow's; ``--force`` overwrites; ``-q/--quiet`` drops progress bars and
summaries. Progress bars go to stderr and only to a terminal; stdout carries results.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich.console import Console
from typer.core import TyperCommand, TyperGroup

from nmpc import NmpcError

__all__ = [
    "EXIT_USAGE",
    "SEED_MAX",
    "OneLineErrorGroup",
    "PlainCommand",
    "console",
    "err_console",
    "force_option",
    "handle_errors",
    "quiet_option",
    "seed_option",
    "workflow_argument",
]

EXIT_USAGE = 2
SEED_MAX = 2**32 - 1
# results on stdout, messages on stderr; never wrapped, so piped lines stay whole
console = Console(soft_wrap=True)
err_console = Console(stderr=True, soft_wrap=True)

F = TypeVar("F", bound=Callable[..., Any])
# click's exceptions, from wherever this typer takes click (recent typers vendor it)
_CLICK_EXC = sys.modules[typer.BadParameter.__module__]
# click >= 8.2: a group called without arguments prints its help through this error
_NO_ARGS_IS_HELP: Any = getattr(_CLICK_EXC, "NoArgsIsHelpError", ())
# click's Abort lives in its exceptions module; typer's vendored click (0.29) has it elsewhere
_ABORT: tuple[type[BaseException], ...] = tuple(
    e for e in (getattr(_CLICK_EXC, "Abort", None), getattr(typer, "Abort", None)) if e is not None
)


def _builtin_names() -> str:
    from nmpc.workflows.schema import builtin_workflow_names

    return ", ".join(builtin_workflow_names())


WORKFLOW_HELP = f"Workflow file, or a built-in name: {_builtin_names()}."


def workflow_argument(default: Any = ..., extra_help: str = "") -> Any:
    """The positional ``WORKFLOW`` argument (``default`` ``None``: optional)."""
    return typer.Argument(
        default,
        metavar="WORKFLOW",
        help=WORKFLOW_HELP + (f" {extra_help}" if extra_help else ""),
        show_default=False,
    )


def seed_option(default_help: str = "the workflow's seed") -> Any:
    return typer.Option(
        None,
        "--seed",
        min=0,
        max=SEED_MAX,
        metavar="SEED",
        help=f"Seed, 0 <= SEED < 2**32 [default: {default_help}].",
        show_default=False,
    )


def out_option(metavar: str, help: str) -> Any:
    """``--out/-o``: where a command writes (``help`` states the default)."""
    return typer.Option(None, "--out", "-o", metavar=metavar, help=help, show_default=False)


def force_option(what: str) -> Any:
    return typer.Option(False, "--force", help=f"Overwrite {what}.")


def quiet_option(what: str = "no summary") -> Any:
    return typer.Option(
        False,
        "--quiet",
        "-q",
        help=f"No progress bar, {what} (bars are drawn on stderr, and only on a terminal).",
    )


def handle_errors(fn: F) -> F:
    """Turn an :class:`NmpcError` (or a stray OS/value error from bad input) into
    ``error: <one line>`` on stderr and exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except NmpcError as err:
            msg = " ".join(str(err).split())
            print(f"error: {msg}", file=sys.stderr)
            raise typer.Exit(EXIT_USAGE) from None
        except OSError as err:  # disk full, file too large, a path that cannot be written
            from nmpc.data.artefact import describe_os_error

            print(f"error: {describe_os_error(err)}", file=sys.stderr)
            raise typer.Exit(EXIT_USAGE) from None
        except MemoryError:
            print("error: out of memory", file=sys.stderr)
            raise typer.Exit(EXIT_USAGE) from None
        except KeyboardInterrupt:
            print("error: interrupted", file=sys.stderr)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


class OneLineErrorGroup(TyperGroup):
    """The root command group: a usage error (unknown option, bad value, missing
    argument, seed out of range) is one line ``error: ...`` on stderr, exit code 2,
    like every other bad input."""

    def main(self, *args: Any, **kwargs: Any) -> Any:  # click's signature, whatever its version
        if not kwargs.get("standalone_mode", True):
            return super().main(*args, **kwargs)
        try:
            rv = super().main(*args, **{**kwargs, "standalone_mode": False})
        except _NO_ARGS_IS_HELP as err:
            err.show()
            sys.exit(err.exit_code)
        except _CLICK_EXC.ClickException as err:
            msg = " ".join(err.format_message().split())
            where = getattr(err, "ctx", None)
            hint = f" (see '{where.command_path} --help')" if where is not None else ""
            print(f"error: {msg}{hint}", file=sys.stderr)
            sys.exit(err.exit_code)
        except _ABORT:
            print("error: aborted", file=sys.stderr)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


def _arg_name(param: Any) -> str:
    name = param.metavar or (param.name or "").upper()
    if param.nargs != 1 and not name.endswith("..."):
        name += "..."
    return name if param.required else f"[{name}]"


class PlainCommand(TyperCommand):
    """Help as plain text with the arguments named by their metavar in the usage
    line and in the argument list (``WORKFLOW``, ``[DATASET]``, ``RUN.mcap...``),
    with no type annotations such as ``<str>``."""

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        rv = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if param.param_type_name == "argument":
                rv.append(_arg_name(param))
            else:
                rv.extend(param.get_usage_pieces(ctx))
        return rv

    def format_options(self, ctx: Any, formatter: Any) -> None:
        args, opts = [], []
        for param in self.get_params(ctx):
            rec = param.get_help_record(ctx)
            if rec is None:
                continue
            if param.param_type_name == "argument":
                args.append((_arg_name(param), rec[1]))
            else:
                opts.append(rec)
        for title, rows in (("Arguments", args), ("Options", opts)):
            if rows:
                with formatter.section(title):
                    formatter.write_dl(rows)
