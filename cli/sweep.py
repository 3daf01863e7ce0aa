"""``nmpc sweep SWEEP.toml``: many closed-loop runs (local process pool or Ray), one table."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

from nmpc.cli._common import PlainCommand, console, err_console, handle_errors, out_option


def _summary(df, title: str):
    from rich.table import Table

    from nmpc.workflows.sweep import summarize

    groups = summarize(df)
    table = Table(title=title)
    cols = [k for k in groups[0] if k not in _METRIC_KEYS] if groups else []
    for c in cols:
        table.add_column(c)
    # the ratio columns only where the sweep has their reference
    shown = [
        (lb, k)
        for lb, k in _METRIC_LABELS
        if not k.startswith("vs_") or any(g.get(k) is not None for g in groups)
    ]
    for label, _k in shown:
        table.add_column(label, justify="right")
    for g in groups[:30]:
        cells = [_axis_cell(g[c]) for c in cols]
        for _label, k in shown:
            v = g[k]
            if v is None:
                cells.append("n/a")
            elif k.startswith("vs_"):
                cells.append(f"{v:.2f}")
            else:
                cells.append(f"{v * 1e3:.1f}" if k.endswith("_m") else str(v))
        table.add_row(*cells)
    return table


def _axis_cell(v) -> str:
    """An axis value for the table: a table value (stored as JSON) as ``k=v`` pairs."""
    if isinstance(v, str) and v.startswith("{"):
        try:
            d = json.loads(v)
        except ValueError:
            return v
        if isinstance(d, dict):
            return " ".join(f"{k}={json.dumps(x)}" for k, x in d.items())
    return str(v)


_METRIC_LABELS = [
    ("jobs", "jobs"),
    ("failed", "failed"),
    ("RMS med [mm]", "rms_median_m"),
    ("RMS max [mm]", "rms_max_m"),
    ("max err [mm]", "max_error_m"),
    ("min clear [mm]", "min_clearance_m"),
    ("collisions", "collisions"),
    ("violations", "violations"),
    ("× oracle", "vs_oracle"),
    ("× oracle_late", "vs_oracle_late"),
]
_METRIC_KEYS = {k for _l, k in _METRIC_LABELS}


def _builtin_sweeps() -> str:
    from nmpc.workflows.schema import builtin_sweep_names

    return ", ".join(builtin_sweep_names())


@handle_errors
def sweep(
    sweep_file: str = typer.Argument(
        ...,
        metavar="SWEEP",
        help=f"Sweep TOML file, or a built-in sweep: {_builtin_sweeps()}.",
        show_default=False,
    ),
    out: Path | None = out_option(
        "DIR", "Sweep directory [default: data/sweeps/NAME, NAME: the sweep's name]."
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        "-j",
        metavar="N",
        help="Local worker processes, or Ray CPUs of a local Ray [default: the CPU count].",
        show_default=False,
    ),
    ray: str | None = typer.Option(
        None,
        "--ray",
        metavar="ADDRESS",
        help="Run on Ray: 'local' starts one here, 'auto' or HOST:PORT joins a cluster "
        "[default: no Ray, a local process pool].",
        show_default=False,
    ),
    resume: bool = typer.Option(False, "--resume", help="Run only the jobs without a row."),
    retry_failed: bool = typer.Option(
        False, "--retry-failed", help="With --resume: run the failed jobs again too."
    ),
    force: bool = typer.Option(False, "--force", help="Discard an existing results table."),
    json_out: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, no summary."),
) -> None:
    """Run every job of a sweep (axes x random draws x layouts) and write results.parquet;
    exit code 1 if any job failed.

    Writes under data/sweeps/NAME (or --out): results.parquet (one row per job),
    sweep.json, runs/*.mcap, datasets/, models/, layouts/. The progress bar goes to
    stderr (only on a terminal); the summary and the table's path (the last line) to
    stdout.
    """
    from nmpc import NmpcError
    from nmpc.workflows.sweep import load_sweep, read_results, run_sweep

    sw = load_sweep(sweep_file)
    out_dir = out if out is not None else Path("data") / "sweeps" / sw.name
    if workers is not None and workers < 1:
        raise NmpcError("--workers must be >= 1")
    if retry_failed and not resume:
        raise NmpcError("--retry-failed goes with --resume")
    use_ray = ray is not None
    address = None if ray in (None, "local") else ray
    show_bar = err_console.is_terminal and not quiet and not json_out
    log = (lambda m: err_console.print(f"[dim]{m}[/dim]")) if not (quiet or json_out) else None
    if show_bar:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(
            TextColumn("[bold]sweep[/bold] {task.fields[state]}"),
            BarColumn(),
            TimeRemainingColumn(),
            console=err_console,
        ) as bar:
            task = bar.add_task("", total=None, state="preparing")

            def prog(done: int, failed: int, total: int) -> None:
                state = f"done {done - failed} failed {failed} remaining {total - done}"
                bar.update(task, total=total, completed=done, state=state)

            res = run_sweep(
                sw,
                out_dir,
                workers=workers,
                use_ray=use_ray,
                ray_address=address,
                resume=resume,
                retry_failed=retry_failed,
                force=force,
                log=log,
                progress=prog,
            )
    else:
        res = run_sweep(
            sw,
            out_dir,
            workers=workers,
            use_ray=use_ray,
            ray_address=address,
            resume=resume,
            retry_failed=retry_failed,
            force=force,
            log=log,
        )
    df = read_results(res.results)
    failed = int((df["status"] != "ok").sum())
    if json_out:
        from nmpc.workflows.sweep import summarize

        doc = res.to_dict() | {"failed_total": failed, "summary": summarize(df)}
        typer.echo(json.dumps(doc, indent=2, default=str))
    elif not quiet:
        console.print(_summary(df, f"sweep {sw.name}: {len(df)} jobs"))
        console.print(
            f"ran {res.ran}, skipped {res.skipped}, failed {failed}; {res.wall_s:.1f} s on "
            f"{res.executor} ({res.workers} worker{'s' if res.workers > 1 else ''}, "
            f"{os.cpu_count()} cores)"
        )
        for _, r in df[df["status"] != "ok"].head(5).iterrows():
            console.print(f"[red]failed[/red] job {r['job_id']}: {r['error']}")
    if not json_out:
        typer.echo(str(res.results))
    if failed:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add the ``sweep`` command to the root app."""
    app.command("sweep", cls=PlainCommand)(sweep)
