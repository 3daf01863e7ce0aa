"""Progress bars: one convention for every stage.

A bar goes to stderr, and only when stderr is a terminal and the caller is not
quiet; stdout carries results only (paths, summaries), so piping or redirecting
a command gives clean output. Every stage that takes longer than about a second
(collect, train, simulate, report) shows a :class:`StageBar`.
"""

from __future__ import annotations

from typing import Any

__all__ = ["StageBar", "bar_console"]


def bar_console() -> Any:
    """The console bars are drawn on: stderr, never soft-wrapped."""
    from rich.console import Console

    return Console(stderr=True, soft_wrap=True)


class StageBar:
    """A one-task rich progress bar for one stage, a no-op when off.

    ``stage``: the first column (``collect``, ``train``, ...); ``label``: what is
    being done (e.g. ``nominal/neuro``); ``count``: format of the completed/total
    column; ``extra``: further column formats, which may use ``{task.fields[NAME]}``
    of the keyword arguments given to :meth:`update` (initial values in ``fields``).
    Use as a context manager; :attr:`enabled` says whether anything is drawn.
    """

    def __init__(
        self,
        stage: str,
        total: float,
        *,
        label: str = "",
        count: str = "{task.completed:.0f}/{task.total:.0f}",
        extra: tuple[str, ...] = (),
        fields: dict[str, Any] | None = None,
        quiet: bool = False,
        console: Any | None = None,
    ) -> None:
        self.console = console if console is not None else bar_console()
        self.enabled = not quiet and bool(self.console.is_terminal)
        self._bar: Any = None
        self._task: Any = None
        if not self.enabled:
            return
        from rich.markup import escape
        from rich.progress import (
            BarColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        head = f"[bold]{escape(stage)}[/bold]" + (f" {escape(label)}" if label else "")
        self._bar = Progress(
            TextColumn(head),
            BarColumn(),
            TextColumn(count),
            *(TextColumn(c) for c in extra),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=self.console,
            transient=False,
        )
        self._task = self._bar.add_task(stage, total=total, **(fields or {}))

    def update(self, completed: float, **fields: Any) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=completed, **fields)

    def __enter__(self) -> StageBar:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()
