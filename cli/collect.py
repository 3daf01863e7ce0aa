"""``nmpc collect WORKFLOW.toml``: excitation data as one Parquet dataset."""

from __future__ import annotations

from pathlib import Path

import typer

from nmpc.cli._common import console, handle_errors

__all__ = ["register"]


@handle_errors
def _collect(
    workflow: str = typer.Argument(
        ..., metavar="WORKFLOW.toml", help="Workflow file (or a built-in name: paper, fast, smoke)."
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", help="Dataset to write [default: data/datasets/NAME.parquet]."
    ),
    seed: int | None = typer.Option(
        None, "--seed", min=0, help="Seed [default: the workflow's seed]."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing dataset."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, no summary."),
    workers: int = typer.Option(
        1,
        "--workers",
        "-j",
        min=1,
        help="Processes running episodes in parallel (same data for any value).",
    ),
) -> None:
    """Run the plant under the excitation policy and write a Parquet dataset."""
    from nmpc.data.collect import collect
    from nmpc.data.dataset import read_dataset
    from nmpc.workflows.schema import load_workflow

    wf = load_workflow(workflow)
    path = out if out is not None else Path("data") / "datasets" / f"{wf.name}.parquet"
    written = collect(wf, path, seed=seed, force=force, quiet=quiet, workers=workers)
    if not quiet:
        ds = read_dataset(written)
        info = ds.metadata.get("collect", {})
        console.print(
            f"wrote {written}: {len(ds.frame)} samples, {wf.collect.episodes} episodes, "
            f"{info.get('samples_per_s', 0):.0f} samples/s, "
            f"{info.get('overrides', 0)} supervisor overrides, sha256 {ds.sha256[:12]}",
            soft_wrap=True,
        )


def register(app: typer.Typer) -> None:
    """Add the ``collect`` command to the root app."""
    app.command("collect")(_collect)
