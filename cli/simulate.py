"""`nmpc simulate`: closed-loop neuro-NMPC co-simulation with the FMU plant -> MCAP log."""

from __future__ import annotations

from pathlib import Path

import typer

from nmpc.cli._common import console, handle_errors


def _summary_table(metrics: dict, title: str):
    from rich.table import Table

    rows = [
        ("RMS tracking error", "rms_tracking_error_m", 1e3, "mm"),
        ("max tracking error", "max_tracking_error_m", 1e3, "mm"),
        ("RMS path deviation", "rms_path_deviation_m", 1e3, "mm"),
        ("min clearance", "min_clearance_m", 1e3, "mm"),
        ("collisions", "collision_count", 1, ""),
        ("constraint violations", "violation_count", 1, ""),
        ("solver fallbacks", "fallback_count", 1, ""),
        ("step time median", "runtime_median_s", 1e3, "ms"),
        ("step time p99", "runtime_p99_s", 1e3, "ms"),
    ]
    table = Table(title=title, show_header=False)
    for label, key, scale, unit in rows:
        val = metrics.get(key)
        if val is None:
            txt = "n/a"  # e.g. a run shorter than the warm-up excluded from error metrics
        else:
            txt = f"{val * scale:.3f} {unit}" if unit else f"{val}"
        table.add_row(label, txt)
    return table


@handle_errors
def simulate(
    workflow: Path = typer.Argument(
        ..., help="Workflow TOML (or a built-in name: paper, fast, smoke)."
    ),
    model: Path | None = typer.Option(
        None, "--model", "-m", help="Trained model directory (nmpc train)."
    ),
    scenario: str = typer.Option(
        "nominal", "--scenario", "-s", help="Scenario name from the workflow."
    ),
    controller: str = typer.Option(
        "neuro", "--controller", "-c", help="neuro | frozen | oracle | jacobian."
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="MCAP log [default: data/runs/WORKFLOW-SCENARIO-CONTROLLER.mcap]."
    ),
    seed: int | None = typer.Option(None, "--seed", help="Seed [default: the workflow's]."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing log."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, no summary."),
) -> None:
    """Run one scenario in closed loop and write its MCAP log (open it in Foxglove)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from nmpc.controller.closed_loop import preflight
    from nmpc.controller.closed_loop import simulate as run
    from nmpc.data.runlog import read_run
    from nmpc.report import compute_metrics
    from nmpc.workflows import load_workflow

    wf = load_workflow(workflow)
    out = out or Path("data") / "runs" / f"{wf.name}-{scenario}-{controller}.mcap"
    setup = preflight(wf, model, scenario, controller, out, force)  # refuse bad input first
    if quiet:
        path = run(
            wf, model, scenario, controller, out, seed=seed, force=force, quiet=True, setup=setup
        )
    else:
        with Progress(
            TextColumn("[bold]simulate[/bold] {task.description}"),
            BarColumn(),
            TextColumn("{task.completed:.1f}/{task.total:.0f} s sim"),
            TimeRemainingColumn(),
            console=console,
        ) as bar:
            task = bar.add_task(f"{scenario}/{controller}", total=wf.scenario(scenario).duration_s)
            path = run(
                wf,
                model,
                scenario,
                controller,
                out,
                seed=seed,
                force=force,
                progress=lambda t, _total: bar.update(task, completed=t),
                setup=setup,
            )
        metrics = compute_metrics(read_run(path))
        console.print(_summary_table(metrics, f"{wf.name} / {scenario} / {controller}"))
    typer.echo(str(path))


def register(app: typer.Typer) -> None:
    """Add the `simulate` command to the root app."""
    app.command("simulate")(simulate)
