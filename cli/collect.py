"""``nmpc collect WORKFLOW``: excitation data as one Parquet dataset."""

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

__all__ = ["register"]


@handle_errors
def _collect(
    workflow: str = workflow_argument(),
    out: Path | None = out_option(
        "FILE", "Dataset to write [default: data/datasets/NAME.parquet, NAME: the workflow's name]."
    ),
    seed: int | None = seed_option(),
    force: bool = force_option("an existing dataset"),
    quiet: bool = quiet_option("no summary; stdout: only the dataset's path"),
    workers: int = typer.Option(
        1,
        "--workers",
        "-j",
        min=1,
        metavar="N",
        help="Processes running episodes in parallel (same data for any value).",
    ),
) -> None:
    """Run the plant under the excitation policy and write a Parquet dataset.

    Writes data/datasets/NAME.parquet (or --out) and prints its path as the last
    line on stdout, after a one-line summary.
    """
    from nmpc.data.collect import collect
    from nmpc.data.dataset import read_dataset
    from nmpc.workflows.schema import load_workflow

    wf = load_workflow(workflow)
    path = out if out is not None else Path("data") / "datasets" / f"{wf.name}.parquet"
    written = collect(wf, path, seed=seed, force=force, quiet=quiet, workers=workers)
    if not quiet:
        ds = read_dataset(written)
        info = ds.metadata.get("collect", {})
        n = len(ds.frame)
        over = int(info.get("overrides", 0))
        console.print(
            f"{n} samples in {wf.collect.episodes} episodes "
            f"({info.get('samples_per_s', 0):.0f} samples/s), sha256 {ds.sha256[:12]}; "
            f"supervisor overrides: {over} of {n} steps ({100 * over / max(n, 1):.1f} %) "
            "had their random voltage replaced because it would have taken the arm out of "
            "the safe joint box or over the speed limit ([collect] q_low_deg, q_high_deg, "
            "dq_max_deg_s)",
            markup=False,
            highlight=False,
        )
    typer.echo(str(written))


def register(app: typer.Typer) -> None:
    """Add the ``collect`` command to the root app."""
    app.command("collect", cls=PlainCommand)(_collect)
