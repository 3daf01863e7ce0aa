"""``nmpc train DATASET.parquet``: fit the per-joint prediction nets, write a model directory."""

from __future__ import annotations

from pathlib import Path

import typer

from nmpc.cli._common import console, handle_errors

__all__ = ["register"]


@handle_errors
def _train(
    dataset: Path = typer.Argument(
        ..., metavar="DATASET.parquet", help="Dataset from `nmpc collect`."
    ),
    config: str = typer.Option(
        "paper",
        "--config",
        "-c",
        metavar="WORKFLOW.toml",
        help="Workflow file (or a built-in name) with [model] and [train].",
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Model directory to write [default: data/models/NAME]."
    ),
    seed: int | None = typer.Option(
        None, "--seed", min=0, help="Seed [default: the workflow's seed]."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing model directory."),
    onnx: bool = typer.Option(
        False, "--onnx", help="Also export the nets as model.onnx (needs 'onnx')."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, no summary."),
) -> None:
    """Train the prediction model (split by episode, early stopping) and report held-out RMSE."""
    import warnings

    from nmpc.controller.model import read_model_meta
    from nmpc.controller.train import train
    from nmpc.workflows.schema import load_workflow

    wf = load_workflow(config)
    path = out if out is not None else Path("data") / "models" / wf.name
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        written = train(dataset, wf, path, seed=seed, force=force, onnx=onnx, quiet=quiet)
    for w in caught:
        typer.echo(f"warning: {w.message}", err=True)
    if quiet:
        return
    m = read_model_meta(written)["metrics"]
    console.print(f"wrote {written}  (held-out {m['n_samples']} samples)")
    for key, label in (("one_step_rmse", "1-step"), ("5_step_rmse", "5-step")):
        if key not in m:
            continue
        for name, vals in m[key].items():
            console.print(
                f"  {label} RMSE {name:>8} [deg]: "
                + "  ".join(f"{v * 57.29577951308232:8.3f}" for v in vals)
            )


def register(app: typer.Typer) -> None:
    """Add the ``train`` command to the root app."""
    app.command("train")(_train)
