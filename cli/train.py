"""``nmpc train WORKFLOW [DATASET]``: fit the per-joint prediction nets, write a model directory."""

from __future__ import annotations

from pathlib import Path
from typing import Any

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

__all__ = ["register"]


def rmse_table(metrics: dict[str, Any], Ts: float) -> Any:
    """The held-out RMSE of the model and of two naive baselines, per joint, in degrees."""
    import math

    from rich.table import Table
    from rich.text import Text

    table = Table(
        title=Text(f"held-out joint-angle prediction RMSE [deg], {metrics['n_samples']} samples"),
        title_justify="left",
        caption=Text(
            "model: the trained nets; hold: q(k+n) = q(k); "
            "velocity: q moves on with the last measured dq"
        ),
        caption_justify="left",
    )
    table.add_column("horizon")
    table.add_column("predictor")
    for j in range(1, 5):
        table.add_column(Text(f"q{j} [deg]"), justify="right")
    for key, horizon in (("one_step_rmse", 1), ("5_step_rmse", 5)):
        for name, vals in metrics.get(key, {}).items():
            table.add_row(
                f"{horizon}-step ({horizon * Ts:g} s)",
                name,
                *(f"{math.degrees(v):.3f}" for v in vals),
            )
    return table


@handle_errors
def _train(
    workflow: str = workflow_argument(extra_help="Its [model] and [train] sections are used."),
    dataset: Path | None = typer.Argument(
        None,
        metavar="DATASET",
        help="Parquet dataset from `nmpc collect` [default: data/datasets/NAME.parquet].",
        show_default=False,
    ),
    out: Path | None = out_option(
        "DIR", "Model directory to write [default: data/models/NAME, NAME: the workflow's name]."
    ),
    seed: int | None = seed_option("the workflow's seed"),
    force: bool = force_option("an existing model directory"),
    onnx: bool = typer.Option(
        False, "--onnx", help="Also export the nets as model.onnx (needs 'onnx')."
    ),
    quiet: bool = quiet_option("no RMSE table; stdout: only the model directory"),
) -> None:
    """Train the prediction model (split by episode, early stopping) and report held-out RMSE.

    Writes data/models/NAME (or --out): model.json and weights.safetensors; prints
    the held-out RMSE table and, as the last line on stdout, the directory.
    """
    import warnings

    from nmpc.controller.numpy_model import read_model_meta
    from nmpc.controller.train import train
    from nmpc.workflows.schema import load_workflow

    wf = load_workflow(workflow)
    data = dataset if dataset is not None else Path("data") / "datasets" / f"{wf.name}.parquet"
    path = out if out is not None else Path("data") / "models" / wf.name
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        written = train(data, wf, path, seed=seed, force=force, onnx=onnx, quiet=quiet)
    for w in caught:
        typer.echo(f"warning: {w.message}", err=True)
    if not quiet:
        console.print(rmse_table(read_model_meta(written)["metrics"], wf.Ts))
    typer.echo(str(written))


def register(app: typer.Typer) -> None:
    """Add the ``train`` command to the root app."""
    app.command("train", cls=PlainCommand)(_train)
