"""`nmpc simulate`: closed-loop neuro-NMPC co-simulation with the FMU plant -> MCAP log."""

from __future__ import annotations

from pathlib import Path

import typer

from nmpc.cli._common import (
    PlainCommand,
    console,
    force_option,
    handle_errors,
    out_option,
    quiet_option,
    seed_option,
    workflow_argument,
)
from nmpc.controller.kinds import CONTROLLERS, KINDS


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
        ("latency (solve) median", "solve_time_median_s", 1e3, "ms"),
        ("latency (solve) p99", "solve_time_p99_s", 1e3, "ms"),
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
    workflow: str = workflow_argument(),
    model: Path | None = typer.Option(
        None,
        "--model",
        "-m",
        metavar="DIR",
        help="Trained model directory from `nmpc train`, needed by neuro and frozen "
        "[default: data/models/NAME if it exists].",
        show_default=False,
    ),
    scenario: str = typer.Option(
        "nominal", "--scenario", "-s", metavar="NAME", help="Scenario name from the workflow."
    ),
    controller: str = typer.Option(
        "neuro",
        "--controller",
        "-c",
        metavar="KIND",
        help="Controller: " + ", ".join(CONTROLLERS) + ".",
    ),
    out: Path | None = out_option(
        "FILE", "MCAP run log to write [default: data/runs/NAME-SCENARIO-KIND.mcap]."
    ),
    seed: int | None = seed_option(),
    force: bool = force_option("an existing run log"),
    quiet: bool = quiet_option("no metrics table; stdout: only the log's path"),
) -> None:
    """Run one scenario in closed loop and write its MCAP run log.

    Writes data/runs/NAME-SCENARIO-KIND.mcap (or --out), prints a metrics table
    and, as the last line on stdout, the log's path. Open the log in Foxglove, or
    turn it into figures with `nmpc report`.
    """
    from nmpc.controller.closed_loop import preflight
    from nmpc.controller.closed_loop import simulate as run
    from nmpc.data.runlog import read_run
    from nmpc.report import compute_metrics
    from nmpc.workflows import load_workflow

    wf = load_workflow(workflow)
    out = out or Path("data") / "runs" / f"{wf.name}-{scenario}-{controller}.mcap"
    if model is None and controller in KINDS and KINDS[controller].needs_model:
        default_model = Path("data") / "models" / wf.name  # where `nmpc train` writes
        model = default_model if default_model.exists() else None
    setup = preflight(wf, model, scenario, controller, out, force)  # refuse bad input first
    path = run(
        wf, model, scenario, controller, out, seed=seed, force=force, quiet=quiet, setup=setup
    )
    if not quiet:
        metrics = compute_metrics(read_run(path))
        console.print(_summary_table(metrics, f"{wf.name} / {scenario} / {controller}"))
    typer.echo(str(path))


def register(app: typer.Typer) -> None:
    """Add the `simulate` command to the root app."""
    app.command("simulate", cls=PlainCommand)(simulate)
